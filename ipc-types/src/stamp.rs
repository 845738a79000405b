//! The wall-clock stamp every message carries (`stamp_ns`): receivers use it for the
//! staleness rules and the world for its round-trip statistics.

/// Wall clock in ns since the Unix epoch (0 if the clock is before it).
pub fn now_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}
