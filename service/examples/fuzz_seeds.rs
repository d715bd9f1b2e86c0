//! Writes the seed corpora of the fuzz targets in `fuzz/`: valid requests
//! built from the service's warm-up ticks (tracks, detections, friendlies,
//! attackers), so libFuzzer starts from inputs that pass validation. Run by
//! `fuzz/run.sh` (`cargo run -p service --example fuzz_seeds`).

use prost::Message;

fn main() -> std::io::Result<()> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus");
    let act = root.join("act_request");
    let enc = root.join("observation_encoding");
    std::fs::create_dir_all(&act)?;
    std::fs::create_dir_all(&enc)?;
    for i in 0..8u64 {
        let t = service::models::warmup_tick(i);
        let req = wire::convert::request_from_tick(&t);
        std::fs::write(act.join(format!("warmup-{i}")), req.encode_to_vec())?;
        let next = wire::convert::request_from_tick(&service::models::warmup_tick(i + 1));
        let mut two = req.encode_length_delimited_to_vec();
        two.extend(next.encode_length_delimited_to_vec());
        std::fs::write(enc.join(format!("warmup-{i}")), two)?;
    }
    println!("wrote seeds under {}", root.display());
    Ok(())
}
