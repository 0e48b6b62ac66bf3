//! Writes the closed-form testkit world (the one the tests use) to a directory, so that
//! external tools (the official devkit, see `tools/devkit/`) can read exactly what the tests do.
//!
//! `cargo run --release -p hyperdet-data --example write_testkit -- OUT_DIR [ascii|binary|binary_compressed]`

use hyperdet_data::pcd::DataEncoding;
use hyperdet_data::truckscenes::testkit::{TinySpec, write_tiny};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let out = args
        .next()
        .ok_or("usage: write_testkit OUT_DIR [encoding]")?;
    let encoding = match args.next().as_deref() {
        None | Some("binary_compressed") => DataEncoding::BinaryCompressed,
        Some("binary") => DataEncoding::Binary,
        Some("ascii") => DataEncoding::Ascii,
        Some(other) => return Err(format!("unknown encoding {other}").into()),
    };
    let spec = TinySpec {
        encoding,
        ..TinySpec::default()
    };
    let t = write_tiny(std::path::Path::new(&out), &spec)?;
    println!(
        "wrote {} scenes, {} samples, {} sample_data to {out}",
        t.scene.len(),
        t.sample.len(),
        t.sample_data.len()
    );
    Ok(())
}
