//! The sim client's run ids (what to simulate is `sim::setup`).

/// A run id: unique enough to keep two runs against one service apart in its
/// session table (process id and start time).
pub fn run_id() -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    format!(
        "{:x}{:05x}",
        std::process::id(),
        t.subsec_micros() ^ (t.as_secs() as u32 & 0xfffff)
    )
}
