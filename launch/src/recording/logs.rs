//! The processes' log files as `foxglove.Log` messages: every `*.log` of a run's log
//! directory, read whole (`swarm export mcap`) or followed as it grows (the recorder).

use super::RecordingError;
use foxglove::messages::Log;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One log message: a line that starts with a timestamp and the lines after it that do not.
#[derive(Debug, Clone, PartialEq)]
pub struct LogEntry {
    pub time_ns: u64,
    /// foxglove.LogLevel: 0 unknown, 1 debug, 2 info, 3 warning, 4 error, 5 fatal.
    pub level: u8,
    pub message: String,
    /// The process (the file's stem).
    pub name: String,
    /// The file, relative to the run directory.
    pub file: String,
    /// 1-based line of the message's first line.
    pub line: u32,
}

/// A log file's process (its stem) and its path relative to the run directory.
fn names(path: &Path) -> (String, String) {
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let file = format!(
        "logs/{}",
        path.file_name().unwrap_or_default().to_string_lossy()
    );
    (name, file)
}

impl LogEntry {
    /// As Foxglove's log message.
    pub fn message(&self) -> Log {
        Log {
            timestamp: super::timestamp(self.time_ns),
            level: i32::from(self.level),
            message: self.message.clone(),
            name: self.name.clone(),
            file: self.file.clone(),
            line: self.line,
        }
    }
}

/// Follows every `*.log` of a directory as processes append to it: each [`Self::poll`]
/// returns the entries completed since the last (an entry is complete once a later line
/// starts with a timestamp, or when the tail is flushed at the end).
#[derive(Debug, Default)]
pub struct LogTail {
    dir: PathBuf,
    files: BTreeMap<PathBuf, FileTail>,
}

#[derive(Debug, Default)]
struct FileTail {
    /// Bytes read so far.
    offset: u64,
    /// Lines read, for the entries' line numbers.
    lines: u32,
    /// A line without its newline yet.
    partial: Vec<u8>,
    /// The entry still open (continuation lines may follow).
    open: Option<LogEntry>,
}

impl LogTail {
    /// Follows `dir` (which may not exist yet).
    pub fn new(dir: &Path) -> Self {
        Self {
            dir: dir.to_path_buf(),
            files: BTreeMap::new(),
        }
    }

    /// The entries completed since the last call, oldest first; `flush`: also the open ones
    /// (at the end of the run). Unreadable files are skipped until they read.
    pub fn poll(&mut self, flush: bool) -> Vec<LogEntry> {
        use std::io::{Read, Seek, SeekFrom};
        let mut out = Vec::new();
        let Ok(dir) = std::fs::read_dir(&self.dir) else {
            return out;
        };
        let mut paths: Vec<PathBuf> = dir
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|e| e == "log"))
            .collect();
        paths.sort();
        for path in paths {
            let tail = self.files.entry(path.clone()).or_default();
            let Ok(mut f) = std::fs::File::open(&path) else {
                continue;
            };
            let mut fresh = Vec::new();
            if f.seek(SeekFrom::Start(tail.offset)).is_ok() && f.read_to_end(&mut fresh).is_ok() {
                tail.offset += fresh.len() as u64;
            }
            tail.partial.extend_from_slice(&fresh);
            let (name, file) = names(&path);
            while let Some(nl) = tail.partial.iter().position(|b| *b == b'\n') {
                let line: Vec<u8> = tail.partial.drain(..=nl).collect();
                let line = String::from_utf8_lossy(&line[..nl]).into_owned();
                tail.lines += 1;
                match parse_log_line(&line) {
                    Some((time_ns, level, message)) => {
                        if let Some(done) = tail.open.take() {
                            out.push(done);
                        }
                        tail.open = Some(LogEntry {
                            time_ns,
                            level,
                            message: message.to_string(),
                            name: name.clone(),
                            file: file.clone(),
                            line: tail.lines,
                        });
                    }
                    None => match tail.open.as_mut() {
                        Some(e) => {
                            e.message.push('\n');
                            e.message.push_str(&line);
                        }
                        // Before the first stamp (a process's stderr at start): its own entry.
                        None => out.push(LogEntry {
                            time_ns: ipc_types::stamp::now_ns(),
                            level: 0,
                            message: line,
                            name: name.clone(),
                            file: file.clone(),
                            line: tail.lines,
                        }),
                    },
                }
            }
            if flush {
                out.extend(tail.open.take());
            }
        }
        for e in &mut out {
            e.message.truncate(e.message.trim_end().len());
        }
        out.sort_by_key(|e| e.time_ns);
        out
    }
}

/// Every entry of every `*.log` in `dir`, merged in time order (none if `dir` is missing).
pub fn read_logs(dir: &Path) -> Result<Vec<LogEntry>, RecordingError> {
    let log_error = |path: &Path| {
        let path = path.display().to_string();
        move |source| RecordingError::Log { path, source }
    };
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(log_error(dir))? {
        let path = entry.map_err(log_error(dir))?.path();
        if path.extension().is_some_and(|e| e == "log") && path.is_file() {
            files.push(path);
        }
    }
    files.sort();
    let mut entries = Vec::new();
    for path in files {
        let bytes = std::fs::read(&path).map_err(log_error(&path))?;
        let (name, file) = names(&path);
        // A file with no timestamp at all (e.g. only a panic on stderr) is placed at its
        // modification time.
        let modified_ns = std::fs::metadata(&path)
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos() as u64);
        entries.extend(parse_log(
            &String::from_utf8_lossy(&bytes),
            &name,
            &file,
            modified_ns,
        ));
    }
    // Stable: lines of one file with equal stamps keep their order.
    entries.sort_by_key(|e| e.time_ns);
    Ok(entries)
}

/// Splits one log file into entries. A line that does not start with an RFC 3339 timestamp
/// continues the previous entry's message; lines before the first timestamp (stderr output
/// of a starting process) form an entry of unknown level at the first timestamp.
pub fn parse_log(text: &str, name: &str, file: &str, fallback_ns: u64) -> Vec<LogEntry> {
    let mut entries: Vec<LogEntry> = Vec::new();
    let mut leading: Option<LogEntry> = None;
    for (k, line) in text.lines().enumerate() {
        let line_no = k as u32 + 1;
        match parse_log_line(line) {
            Some((time_ns, level, message)) => entries.push(LogEntry {
                time_ns,
                level,
                message: message.to_string(),
                name: name.to_string(),
                file: file.to_string(),
                line: line_no,
            }),
            None => match entries.last_mut().or(leading.as_mut()) {
                Some(e) => {
                    e.message.push('\n');
                    e.message.push_str(line);
                }
                None => {
                    leading = Some(LogEntry {
                        time_ns: fallback_ns,
                        level: 0,
                        message: line.to_string(),
                        name: name.to_string(),
                        file: file.to_string(),
                        line: line_no,
                    })
                }
            },
        }
    }
    if let Some(mut first) = leading {
        if let Some(e) = entries.first() {
            first.time_ns = e.time_ns;
        }
        entries.insert(0, first);
    }
    for e in &mut entries {
        e.message.truncate(e.message.trim_end().len());
    }
    entries
}

/// `2026-12-17T14:33:25.123456Z  INFO tick{tick=3}: message k=v` (tracing-subscriber's
/// default format) -> (ns since the epoch, foxglove level, the rest after the level).
pub fn parse_log_line(line: &str) -> Option<(u64, u8, &str)> {
    let (stamp, rest) = line.split_once(' ')?;
    let time = humantime::parse_rfc3339(stamp).ok()?;
    let time_ns = time.duration_since(std::time::UNIX_EPOCH).ok()?.as_nanos() as u64;
    let rest = rest.trim_start();
    let (word, message) = rest.split_once(' ').unwrap_or((rest, ""));
    let level = match word {
        "TRACE" | "DEBUG" => 1,
        "INFO" => 2,
        "WARN" => 3,
        "ERROR" => 4,
        _ => return Some((time_ns, 0, rest)),
    };
    Some((time_ns, level, message.trim_start()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_lines_parse_tracing_s_default_format() {
        let (ns, level, rest) =
            parse_log_line("2026-12-17T14:33:25.123456Z  INFO tick{tick=3}: message k=v").unwrap();
        assert_eq!(level, 2);
        assert_eq!(rest, "tick{tick=3}: message k=v");
        assert_eq!(ns % 1_000_000_000, 123_456_000);
        assert_eq!(
            ns,
            humantime::parse_rfc3339("2026-12-17T14:33:25.123456Z")
                .unwrap()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos() as u64
        );
        assert_eq!(parse_log_line("2026-12-17T14:33:25Z ERROR x").unwrap().1, 4);
        assert_eq!(parse_log_line("2026-12-17T14:33:25Z TRACE x").unwrap().1, 1);
        // A stamp without a level word: unknown level, the whole rest is the message.
        assert_eq!(
            parse_log_line("2026-12-17T14:33:25Z plain text").unwrap(),
            (1_797_518_005_000_000_000, 0, "plain text")
        );
        for continuation in [
            "  formation for 8: 69 ticks",
            "",
            "error: x",
            "thread 'main' panicked",
        ] {
            assert!(parse_log_line(continuation).is_none(), "{continuation:?}");
        }
    }

    #[test]
    fn a_followed_log_gives_each_entry_once_with_its_continuation_lines() {
        let dir = std::env::temp_dir().join(format!("log-tail-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let log = dir.join("world.log");
        std::fs::write(
            &log,
            "2026-12-17T14:33:25Z  INFO up\n2026-12-17T14:33:26Z  WARN a\n  b",
        )
        .unwrap();
        let mut tail = LogTail::new(&dir);
        let first = tail.poll(false);
        assert_eq!(first.len(), 1, "{first:?}");
        assert_eq!((first[0].message.as_str(), first[0].level), ("up", 2));
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new().append(true).open(&log).unwrap();
        f.write_all(b"\n2026-12-17T14:33:27Z ERROR c\n").unwrap();
        let second = tail.poll(false);
        assert_eq!(second.len(), 1);
        assert_eq!((second[0].message.as_str(), second[0].line), ("a\n  b", 2));
        assert!(tail.poll(false).is_empty());
        let last = tail.poll(true);
        assert_eq!(
            (last.len(), last[0].message.as_str(), last[0].file.as_str()),
            (1, "c", "logs/world.log")
        );
        assert_eq!(last[0].message().level, 4);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
