//! Fuzzes the refinement cache's readers: cloud files (`hyperdet-data`'s `cloud_file`, an
//! `HDCL` container) and the cache directory (`refine::cache`: its `manifest.json` and the
//! entries it lists).
//!
//! The first byte picks the case. Even: the rest is a cloud file (bit 1 writes the `HDCL` magic
//! and version over its first 8 bytes, bit 2 appends the right checksum), decoded. Odd: the rest
//! is `manifest.json` and an entry, split at the first `\0`, written to a fresh directory; the
//! cache is opened with the manifest's own key (when it is a refinement key) and every listed
//! keyframe is read (the entry file stands for the first listed token that is a plain file
//! name). Every step gives a value or an error, never a panic, an abort or an unbounded
//! allocation.

use hyperdet_data::cloud_file;
use hyperdet_data::hash::fnv1a;
use hyperdet_data::refine::cache::{Cache, RefineCache, RefineKey};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// A scratch directory of this process (tmpfs where there is one).
fn scratch() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let base = if Path::new("/dev/shm").is_dir() {
            PathBuf::from("/dev/shm")
        } else {
            std::env::temp_dir()
        };
        let d = base.join(format!("hyperdet-fuzz-cache-{}", std::process::id()));
        std::fs::create_dir_all(&d).expect("scratch dir");
        d
    })
}

fn plain_name(token: &str) -> bool {
    !token.is_empty()
        && token.len() < 200
        && token != "."
        && token != ".."
        && !token.contains(['/', '\\', '\0'])
}

/// One input of the `cloud_cache` target (`fuzz/fuzz_targets/cloud_cache.rs`).
pub fn run(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    if mode & 1 == 0 {
        let mut bytes = rest.to_vec();
        if mode & 2 != 0 && bytes.len() >= 8 {
            bytes[..4].copy_from_slice(&cloud_file::KIND.magic);
            bytes[4..8].copy_from_slice(&cloud_file::FORMAT_VERSION.to_le_bytes());
        }
        if mode & 4 != 0 {
            let sum = fnv1a(&bytes);
            bytes.extend_from_slice(&sum.to_le_bytes());
        }
        let _ = cloud_file::decode(&bytes, Path::new("fuzz.hdcl"));
        return;
    }
    let (manifest, entry) = match rest.iter().position(|&b| b == 0) {
        Some(i) => (&rest[..i], &rest[i + 1..]),
        None => (rest, &[][..]),
    };
    let dir = scratch();
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).expect("scratch dir");
    std::fs::write(RefineCache::manifest_path(dir), manifest).expect("write manifest");
    let key: Option<RefineKey> = serde_json::from_slice::<serde_json::Value>(manifest)
        .ok()
        .and_then(|v| serde_json::from_value(v.get("key")?.clone()).ok());
    let Some(key) = key else {
        return;
    };
    let Ok(cache) = Cache::open(dir, &key) else {
        return;
    };
    if let Some(t) = cache.manifest().keyframes.iter().find(|t| plain_name(t)) {
        std::fs::write(RefineCache::entry_path(dir, t), entry).expect("write entry");
    }
    for t in cache.manifest().keyframes.iter().filter(|t| plain_name(t)) {
        let _ = cache.read(t);
    }
    let _ = cache.verify();
}
