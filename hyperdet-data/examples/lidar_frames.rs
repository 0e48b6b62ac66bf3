//! Writes the ray-cast LiDAR test frames of `hyperdet_data::ground::testkit` as PCD files
//! (`x y z intensity`, float32, binary_compressed) plus `frames.json`, which says how to
//! regenerate each frame and the hash of its exact values. `tools/fixtures/patchwork_fixtures.py`
//! turns such a directory into reference fixtures for `tests/patchwork_parity.rs`.
//!
//! `cargo run --release -p hyperdet-data --example lidar_frames -- OUT_DIR [--seed N]
//! [--frames N] [--columns N] [--beams N] [--no-quantize]`

use hyperdet_data::ground::testkit::{LidarSceneSpec, lidar_sequence};
use hyperdet_data::pcd::{DataEncoding, write_pcd};
use serde_json::json;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let mut out = None;
    let mut spec = LidarSceneSpec::default();
    while let Some(a) = args.next() {
        let mut num = |name: &str| -> Result<u64, Box<dyn std::error::Error>> {
            let v = args.next().ok_or(format!("{name} needs a value"))?;
            Ok(v.parse::<u64>().map_err(|e| format!("{name} {v}: {e}"))?)
        };
        match a.as_str() {
            "--seed" => spec.seed = num("--seed")?,
            "--frames" => spec.frames = num("--frames")? as usize,
            "--columns" => spec.columns = num("--columns")? as usize,
            "--beams" => spec.beams = num("--beams")? as usize,
            "--no-quantize" => spec.quantize = false,
            s if s.starts_with("--") => return Err(format!("unknown option {s}").into()),
            s => out = Some(std::path::PathBuf::from(s)),
        }
    }
    let out = out.ok_or(
        "usage: lidar_frames OUT_DIR [--seed N] [--frames N] [--columns N] [--beams N] [--no-quantize]",
    )?;
    std::fs::create_dir_all(&out)?;
    let t0 = std::time::Instant::now();
    let frames = lidar_sequence(&spec);
    let mut entries = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let file = format!("frame_{i:03}.pcd");
        write_pcd(
            &out.join(&file),
            &f.to_table(),
            DataEncoding::BinaryCompressed,
        )?;
        entries.push(json!({
            "file": file,
            "index": i,
            "points": f.xyz.len(),
            "hash": format!("{:016x}", f.hash()),
        }));
        println!("{file}: {} points", f.xyz.len());
    }
    let manifest = json!({
        "generator": "hyperdet_data::ground::testkit::lidar_frame",
        "spec": spec,
        "frames": entries,
    });
    std::fs::write(
        out.join("frames.json"),
        serde_json::to_string_pretty(&manifest)? + "\n",
    )?;
    println!(
        "wrote {} frames to {} in {:.2} s",
        frames.len(),
        out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
