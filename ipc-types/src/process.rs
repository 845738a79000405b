//! Plumbing every swarm process shares: one log file per process and a termination flag.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use tracing_subscriber::fmt::format::FmtSpan;
use tracing_subscriber::EnvFilter;

/// Why logging could not start.
#[derive(Debug, thiserror::Error)]
pub enum LogInitError {
    /// The log directory or file could not be created.
    #[error("cannot create log file {path}: {source}")]
    File {
        path: String,
        source: std::io::Error,
    },
}

/// Sends this process's tracing output to `<log_dir>/<name>.log` (or stderr when `log_dir`
/// is `None`). Lines are written unbuffered so that a SIGKILLed process still leaves every
/// line it logged. `RUST_LOG` overrides the default level `info`. iceoryx2's own messages
/// arrive through its `tracing` feature at error level.
pub fn init_logging(log_dir: Option<&Path>, name: &str) -> Result<Option<PathBuf>, LogInitError> {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    // iceoryx2's warnings dump whole port structs (e.g. when a peer has just exited); its
    // errors are what an operator needs.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false)
        .with_span_events(FmtSpan::NONE);
    match log_dir {
        Some(dir) => {
            let path = dir.join(format!("{name}.log"));
            let err = |source| LogInitError::File {
                path: path.display().to_string(),
                source,
            };
            std::fs::create_dir_all(dir).map_err(err)?;
            let file = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .map_err(err)?;
            // try_init: a second call (tests) keeps the first subscriber.
            let _ = builder
                .with_ansi(false)
                .with_writer(Arc::new(file))
                .try_init();
            Ok(Some(path))
        }
        None => {
            // Colours only on a terminal: a launcher's child writes stderr into a log file.
            use std::io::IsTerminal;
            let ansi = std::io::stderr().is_terminal();
            let _ = builder
                .with_ansi(ansi)
                .with_writer(std::io::stderr)
                .try_init();
            Ok(None)
        }
    }
}

/// A flag raised by SIGINT or SIGTERM. Processes poll it in their loops and shut down
/// cleanly (iceoryx2's own signal handling is disabled, see `SwarmNode::create`).
pub fn termination_flag() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // Registration fails only for forbidden signals, which these are not.
        let _ = signal_hook::flag::register(sig, Arc::clone(&flag));
    }
    flag
}

/// Ends a panic's report on stderr with one `error: panicked at <file>:<line>: <message>`
/// line (after the usual message) and logs it. A failed process's last `error:` line is
/// what the launcher's summary quotes for it ([`exit_status`] writes one for an error).
pub fn report_panics() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        default(info);
        let payload = info.payload();
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "(no message)".to_string());
        let at = info
            .location()
            .map_or(String::new(), |l| format!(" at {}:{}", l.file(), l.line()));
        let line = format!("panicked{at}: {}", message.replace('\n', " "));
        tracing::error!(error = %line, "panic");
        eprintln!("error: {line}");
    }));
}

/// Turns a binary's result into its exit status, printing the error chain on one line.
/// Printing `Debug` (what `main() -> Result` does) would also symbolise a backtrace when
/// `RUST_BACKTRACE` is set, which can take a second: too slow for "exit within 2 s".
pub fn exit_status<E: std::fmt::Display>(result: Result<(), E>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// The arguments every swarm process takes (flatten into a binary's clap parser).
#[derive(Debug, Clone, clap::Args)]
pub struct ProcessArgs {
    /// The configuration: `--config FILE` (repeatable) and `--set KEY=VALUE` over the
    /// built-in defaults.
    #[command(flatten)]
    pub config: crate::config::ConfigArgs,
    /// Swarm instance name (separates swarms on one machine).
    #[arg(long, default_value = "default")]
    pub instance: String,
    /// Directory for this process's log file (default: stderr).
    #[arg(long)]
    pub log_dir: Option<PathBuf>,
}

/// Why a process could not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    /// Logging could not start.
    #[error(transparent)]
    Log(#[from] LogInitError),
    /// The configuration is unusable.
    #[error(transparent)]
    Config(#[from] crate::ConfigError),
    /// The instance name is unusable.
    #[error(transparent)]
    Instance(#[from] crate::IpcError),
}

impl ProcessArgs {
    /// Starts logging to `<log-dir>/<name>.log` (a panic included, [`report_panics`]), then
    /// loads the config and the instance.
    pub fn start(&self, name: &str) -> Result<(crate::SwarmConfig, crate::Instance), StartError> {
        init_logging(self.log_dir.as_deref(), name)?;
        report_panics();
        let cfg = self.config.load()?.config().clone();
        let instance = crate::Instance::new(&self.instance)?;
        Ok((cfg, instance))
    }
}
