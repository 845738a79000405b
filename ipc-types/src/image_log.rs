//! The image log: the images a process really had, one record per broadcast frame, in a file
//! that crosses from the leader or a follower to the launcher (which exports it to MCAP).
//!
//! The leader appends each semantic image as it went into its encoder, a follower each
//! reconstruction as its decoder produced it. Every record is written with one `write` call
//! on an unbuffered file, so a SIGKILLed process keeps every record it finished; at worst the
//! last one is cut short, and the reader stops there and says so.
//!
//! File layout: a 12-byte header (the magic bytes [`IMAGE_LOG_MAGIC`], then
//! [`IMAGE_LOG_FORMAT`] as a little-endian u32), then records, each a little-endian u32 byte
//! length followed by that many bytes of an [`ImageRecord`] in bincode's standard
//! configuration.

use crate::footprint::GrayImage;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Version of the file layout and of [`ImageRecord`]; readers refuse other versions.
pub const IMAGE_LOG_FORMAT: u32 = 1;

/// The first bytes of every image log.
pub const IMAGE_LOG_MAGIC: [u8; 8] = *b"SBCIMLOG";

const HEADER_LEN: usize = IMAGE_LOG_MAGIC.len() + 4;

/// Largest record the reader accepts. A 64x64 image is about 4.1 kB; a larger length can only
/// come from a corrupt length prefix.
const MAX_RECORD_BYTES: usize = 16 << 20;

/// Which end of the broadcast link an image was taken at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum LinkSide {
    /// The leader's semantic image as it went into the encoder.
    Leader,
    /// A follower's reconstruction as its decoder produced it.
    Follower {
        /// Follower id.
        id: u32,
    },
}

/// One image as a process had it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageRecord {
    /// World tick of the ground truth the frame was rendered from.
    pub tick: u64,
    /// The leader's frame counter (the broadcast header's `frame_id`).
    pub frame_id: u64,
    /// Wall clock (ns since the Unix epoch) when the image existed: the leader's broadcast
    /// stamp, or the moment the follower's decoder finished.
    pub stamp_ns: u64,
    /// Who had the image.
    pub side: LinkSide,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// `width * height` gray values, row-major, 0 black .. 255 white.
    pub pixels: Vec<u8>,
}

impl ImageRecord {
    /// A record of `image`, its values in [0, 1] quantised to 0..=255 (out-of-range values
    /// are clamped, NaN becomes 0).
    pub fn from_gray(
        tick: u64,
        frame_id: u64,
        stamp_ns: u64,
        side: LinkSide,
        image: &GrayImage,
    ) -> Self {
        let side_px = image.side as u32;
        Self {
            tick,
            frame_id,
            stamp_ns,
            side,
            width: side_px,
            height: side_px,
            pixels: image
                .pixels
                .iter()
                .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect(),
        }
    }

    /// Whether `pixels` fills exactly `width * height`.
    fn pixels_fill_the_image(&self) -> bool {
        (self.width as usize)
            .checked_mul(self.height as usize)
            .is_some_and(|n| n == self.pixels.len())
    }
}

/// Writing or reading an image log failed.
#[derive(Debug, thiserror::Error)]
pub enum ImageLogError {
    /// File system error.
    #[error("image log {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    /// The file does not start with the image log header.
    #[error("{path} is not an image log (it does not start with the {HEADER_LEN}-byte header)")]
    NotAnImageLog { path: String },
    /// The file was written by a build with another layout.
    #[error("image log {path} has format {found}, this build reads format {expected}")]
    Version {
        path: String,
        found: u32,
        expected: u32,
    },
    /// A complete record could not be decoded.
    #[error("image log {path}: record {index} (at byte {offset}) is malformed: {detail}")]
    Malformed {
        path: String,
        index: usize,
        offset: usize,
        detail: String,
    },
    /// A record could not be written as given.
    #[error("image log {path}: cannot write the record of tick {tick}: {detail}")]
    Encode {
        path: String,
        tick: u64,
        detail: String,
    },
}

/// Appends [`ImageRecord`]s to an image log, one unbuffered write per record.
#[derive(Debug)]
pub struct ImageLogWriter {
    path: PathBuf,
    file: std::fs::File,
    records: u64,
}

impl ImageLogWriter {
    /// Creates (or truncates) the file, and its directory, and writes the header.
    pub fn create(path: &Path) -> Result<Self, ImageLogError> {
        let io = |source| ImageLogError::Io {
            path: path.display().to_string(),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io)?;
        }
        let mut file = std::fs::File::create(path).map_err(io)?;
        let mut header = Vec::with_capacity(HEADER_LEN);
        header.extend_from_slice(&IMAGE_LOG_MAGIC);
        header.extend_from_slice(&IMAGE_LOG_FORMAT.to_le_bytes());
        file.write_all(&header).map_err(io)?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
            records: 0,
        })
    }

    /// Appends one record: its length and bytes in a single write, so a killed process
    /// leaves at most this record incomplete.
    pub fn append(&mut self, record: &ImageRecord) -> Result<(), ImageLogError> {
        let encode_error = |detail: String| ImageLogError::Encode {
            path: self.path.display().to_string(),
            tick: record.tick,
            detail,
        };
        if !record.pixels_fill_the_image() {
            return Err(encode_error(format!(
                "{} pixels do not fill {} x {}",
                record.pixels.len(),
                record.width,
                record.height
            )));
        }
        let payload = bincode::serde::encode_to_vec(record, bincode::config::standard())
            .map_err(|e| encode_error(e.to_string()))?;
        let len = u32::try_from(payload.len())
            .ok()
            .filter(|&n| n as usize <= MAX_RECORD_BYTES)
            .ok_or_else(|| encode_error(format!("{} bytes is too large", payload.len())))?;
        let mut framed = Vec::with_capacity(4 + payload.len());
        framed.extend_from_slice(&len.to_le_bytes());
        framed.extend_from_slice(&payload);
        self.file
            .write_all(&framed)
            .map_err(|source| ImageLogError::Io {
                path: self.path.display().to_string(),
                source,
            })?;
        self.records += 1;
        Ok(())
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Records appended so far.
    pub fn records(&self) -> u64 {
        self.records
    }
}

/// The records of an image log as read back.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ImageLog {
    /// Every complete record, in file order.
    pub records: Vec<ImageRecord>,
    /// Bytes of an incomplete last record that were dropped (0: the file ended cleanly).
    pub truncated_tail_bytes: usize,
}

impl ImageLog {
    /// Reads every complete record. An incomplete last record (the writer was killed
    /// mid-write) ends the reading and is reported in `truncated_tail_bytes`; anything else
    /// malformed is an error naming the file.
    pub fn read(path: &Path) -> Result<Self, ImageLogError> {
        let p = || path.display().to_string();
        let bytes =
            std::fs::read(path).map_err(|source| ImageLogError::Io { path: p(), source })?;
        if bytes.len() < HEADER_LEN || bytes[..IMAGE_LOG_MAGIC.len()] != IMAGE_LOG_MAGIC {
            return Err(ImageLogError::NotAnImageLog { path: p() });
        }
        let mut version = [0u8; 4];
        version.copy_from_slice(&bytes[IMAGE_LOG_MAGIC.len()..HEADER_LEN]);
        let found = u32::from_le_bytes(version);
        if found != IMAGE_LOG_FORMAT {
            return Err(ImageLogError::Version {
                path: p(),
                found,
                expected: IMAGE_LOG_FORMAT,
            });
        }
        let mut records = Vec::new();
        let mut offset = HEADER_LEN;
        while offset < bytes.len() {
            let rest = &bytes[offset..];
            let malformed = |detail: String| ImageLogError::Malformed {
                path: p(),
                index: records.len(),
                offset,
                detail,
            };
            if rest.len() < 4 {
                break;
            }
            let mut prefix = [0u8; 4];
            prefix.copy_from_slice(&rest[..4]);
            let len = u32::from_le_bytes(prefix) as usize;
            if len > MAX_RECORD_BYTES {
                return Err(malformed(format!(
                    "length {len} exceeds the largest record of {MAX_RECORD_BYTES} bytes"
                )));
            }
            let Some(payload) = rest.get(4..4 + len) else {
                break;
            };
            let (record, used): (ImageRecord, usize) =
                bincode::serde::decode_from_slice(payload, bincode::config::standard())
                    .map_err(|e| malformed(e.to_string()))?;
            if used != len {
                return Err(malformed(format!(
                    "{} of its {len} bytes are left over",
                    len - used
                )));
            }
            if !record.pixels_fill_the_image() {
                return Err(malformed(format!(
                    "{} pixels do not fill {} x {}",
                    record.pixels.len(),
                    record.width,
                    record.height
                )));
            }
            records.push(record);
            offset += 4 + len;
        }
        Ok(Self {
            records,
            truncated_tail_bytes: bytes.len() - offset,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("image-log-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    fn record(tick: u64, side: LinkSide) -> ImageRecord {
        let mut image = GrayImage::filled(8, 1.0);
        image.set(tick as usize % 8, 3, 0.0);
        image.set(1, 1, 0.5);
        ImageRecord::from_gray(tick, tick / 2, 1_000 + tick, side, &image)
    }

    fn write(path: &Path, n: u64) -> Vec<ImageRecord> {
        let mut w = ImageLogWriter::create(path).unwrap();
        let recs: Vec<_> = (0..n)
            .map(|t| record(t, LinkSide::Follower { id: 0 }))
            .collect();
        for r in &recs {
            w.append(r).unwrap();
        }
        assert_eq!(w.records(), n);
        recs
    }

    #[test]
    fn round_trip_keeps_every_record() {
        let dir = scratch("round");
        let path = dir.join("nested/leader.bin");
        let mut w = ImageLogWriter::create(&path).unwrap();
        let recs = [record(3, LinkSide::Leader), record(4, LinkSide::Leader)];
        for r in &recs {
            w.append(r).unwrap();
        }
        let log = ImageLog::read(&path).unwrap();
        assert_eq!(log.records, recs);
        assert_eq!(log.truncated_tail_bytes, 0);
        assert_eq!(log.records[0].pixels[3 * 8 + 3], 0);
        assert_eq!(log.records[0].pixels[8 + 1], 128);
        assert_eq!(log.records[0].pixels[0], 255);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn a_record_cut_short_ends_the_reading_with_the_complete_ones() {
        let dir = scratch("cut");
        let path = dir.join("follower-0.bin");
        let recs = write(&path, 3);
        let full = std::fs::read(&path).unwrap();
        let third_start = HEADER_LEN + 4 + bincode_len(&recs[0]) + 4 + bincode_len(&recs[1]);
        assert_eq!(full.len(), third_start + 4 + bincode_len(&recs[2]));
        // Cut inside the third record's payload, then inside its length prefix.
        for cut in [full.len() - 10, third_start + 2] {
            std::fs::write(&path, &full[..cut]).unwrap();
            let log = ImageLog::read(&path).unwrap();
            assert_eq!(log.records, recs[..2]);
            assert_eq!(log.truncated_tail_bytes, cut - third_start);
        }
        let _ = std::fs::remove_dir_all(dir);
    }

    fn bincode_len(r: &ImageRecord) -> usize {
        bincode::serde::encode_to_vec(r, bincode::config::standard())
            .unwrap()
            .len()
    }

    #[test]
    fn malformed_files_are_errors_naming_the_file() {
        let dir = scratch("bad");
        let path = dir.join("leader.bin");
        write(&path, 2);
        let good = std::fs::read(&path).unwrap();
        let name = path.display().to_string();

        let mut other_version = good.clone();
        other_version[8..12].copy_from_slice(&7u32.to_le_bytes());
        let mut garbage_record = good.clone();
        // The first record's payload: 0xff is no valid start of bincode's varint tick.
        for b in &mut garbage_record[HEADER_LEN + 4..HEADER_LEN + 40] {
            *b = 0xff;
        }
        let mut huge_length = good.clone();
        huge_length[HEADER_LEN..HEADER_LEN + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        let cases: [(&[u8], &str); 5] = [
            (b"", "not an image log"),
            (b"PNG\x89 not ours at all", "not an image log"),
            (&other_version, "format 7, this build reads format 1"),
            (&garbage_record, "record 0"),
            (&huge_length, "exceeds the largest record"),
        ];
        for (bytes, needle) in cases {
            std::fs::write(&path, bytes).unwrap();
            let e = ImageLog::read(&path).unwrap_err().to_string();
            assert!(e.contains(&name) && e.contains(needle), "{e}");
        }
        let missing = dir.join("missing.bin");
        let e = ImageLog::read(&missing).unwrap_err().to_string();
        assert!(e.contains(&missing.display().to_string()), "{e}");
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn a_record_whose_pixels_do_not_fill_the_image_is_refused() {
        let dir = scratch("fill");
        let path = dir.join("x.bin");
        let mut w = ImageLogWriter::create(&path).unwrap();
        let mut r = record(1, LinkSide::Leader);
        r.pixels.pop();
        let e = w.append(&r).unwrap_err().to_string();
        assert!(e.contains("63 pixels do not fill 8 x 8"), "{e}");
        assert_eq!(ImageLog::read(&path).unwrap().records.len(), 0);
        let _ = std::fs::remove_dir_all(dir);
    }
}
