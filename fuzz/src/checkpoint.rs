//! Fuzzes the checkpoint reader (`hyperdet-train`'s `run::checkpoint`, an `HDCK` container).
//!
//! The first byte says how the rest becomes a file: bit 0 writes the `HDCK` magic and version 2
//! over its first 8 bytes, bit 1 appends the right FNV-1a checksum (so that the fuzzer reaches
//! the header and the payload instead of stopping at the checksum). The file is decoded; where
//! it decodes, every group is read back as a module's tensors and as Adam moments, and the
//! checkpoint must survive `encode` and `decode` unchanged (its encoding is a fixed point).
//! Every step gives a value or an error, never a panic, an abort or an unbounded allocation.

use hyperdet_data::hash::fnv1a;
use hyperdet_train::run::checkpoint::{Checkpoint, KIND};
use std::path::Path;

/// One input of the `checkpoint` target (`fuzz/fuzz_targets/checkpoint.rs`).
pub fn run(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let mut bytes = rest.to_vec();
    if mode & 1 != 0 && bytes.len() >= 8 {
        bytes[..4].copy_from_slice(&KIND.magic);
        bytes[4..8].copy_from_slice(&KIND.version.to_le_bytes());
    }
    if mode & 2 != 0 {
        let sum = fnv1a(&bytes);
        bytes.extend_from_slice(&sum.to_le_bytes());
    }
    let path = Path::new("fuzz.hdck");
    let Ok(ck) = Checkpoint::decode(&bytes, path) else {
        return;
    };
    for g in &ck.groups {
        let _ = ck.module_tensors(&g.name);
        let _ = ck.adam(&g.name);
    }
    let _ = ck.check_config(&serde_json::Value::Null, path);
    let once = ck.encode().expect("a decoded checkpoint encodes");
    let again = Checkpoint::decode(&once, path).expect("its encoding decodes");
    assert_eq!(
        again.encode().expect("encodes again"),
        once,
        "encode(decode(encode(ck))) differs from encode(ck)"
    );
}
