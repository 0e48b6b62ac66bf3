//! A typed, keyed cache of per-keyframe clouds on disk: the refinement cache of
//! `hyperdet refine` (paper Sec. 3.3-3.4: refined radar plus pseudo-radar targets) and, with
//! another [`CacheKey`] type, the generator's enhanced clouds.
//!
//! Layout of a cache directory: `manifest.json` (a [`Manifest`]: the cache kind, its full key
//! and the key's hash, the keyframes it holds, whether it was finished) and one
//! `<sample_token>.hdcl` per keyframe ([`crate::cloud_file`]), whose `meta` names the kind,
//! the key hash and the token. The key says everything the contents depend on: for the
//! refinement cache the dataset's identity ([`DatasetId`]: canonical root, version, a hash of
//! its table files) and the full [`RefineConfig`] and [`TargetConfig`].
//!
//! Every reader states the key it needs. A cache built under another key is an error naming
//! both keys, the fields that differ and the command that rebuilds it; an unfinished cache, a
//! missing or corrupt listed entry, or an entry of another key is an error naming the file.
//! Nothing is used, or skipped, silently. Documentation: `docs/cache.md`.

use super::{CompensateStats, RefineConfig, TargetConfig, TargetStats, ValidateStats};
use crate::cloud::HyperCloud;
use crate::cloud_file;
use crate::container::ContainerError;
use crate::dataset::Dataset;
use crate::hash::{Fnv1a, fnv1a_hex};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::fmt::Debug;
use std::path::{Path, PathBuf};

/// Version of the manifest layout; a manifest of another version is rebuilt, not misread.
pub const MANIFEST_VERSION: u32 = 2;
/// The manifest's file name in a cache directory.
pub const MANIFEST: &str = "manifest.json";

/// What a kind of cache is keyed by.
pub trait CacheKey: Serialize + DeserializeOwned + Debug + Clone + PartialEq {
    /// The kind's name, written in the manifest and every entry (`"refine"`, `"enhanced"`).
    const KIND: &'static str;
    /// What an entry records besides its cloud (statistics of how it was made).
    type Entry: Serialize + DeserializeOwned + Debug + Clone;
    /// The command that (re)builds a cache of this key into `dir`.
    fn rebuild_command(&self, dir: &Path) -> String;
}

/// The identity of a dataset: where it is, which version, and what its tables hold.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetId {
    /// Canonical root path.
    pub root: PathBuf,
    pub version: String,
    /// FNV-1a over the name, length and bytes of every `*.json` table of the version
    /// directory, in name order.
    pub tables: String,
}

impl DatasetId {
    /// The identity of an open dataset (reads its table files once more to hash them).
    pub fn of(ds: &Dataset) -> Result<Self, CacheError> {
        let root = ds.root();
        let vdir = root.join(ds.version());
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| CacheError::Io { path, source }
        };
        let mut names: Vec<PathBuf> = std::fs::read_dir(&vdir)
            .map_err(io(&vdir))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "json"))
            .collect();
        names.sort();
        let mut h = Fnv1a::new();
        for p in &names {
            let bytes = std::fs::read(p).map_err(io(p))?;
            h.write(p.file_name().unwrap_or_default().as_encoded_bytes());
            h.write(&(bytes.len() as u64).to_le_bytes());
            h.write(&bytes);
        }
        Ok(Self {
            root: root.canonicalize().map_err(io(root))?,
            version: ds.version().to_string(),
            tables: format!("{:016x}", h.finish()),
        })
    }
}

/// The key of a refinement cache.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefineKey {
    pub dataset: DatasetId,
    pub refine: RefineConfig,
    /// The pseudo-radar target parameters; `None`: built without targets.
    pub targets: Option<TargetConfig>,
}

/// The fields of a [`RefineKey`] that the refined (measured) points depend on: what a reader
/// that drops the pseudo-radar points (the detector's training) must match.
pub const MEASURED_FIELDS: &[&str] = &["dataset", "refine"];

/// What one refinement cache entry records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefineEntry {
    pub scene: String,
    /// Refined returns (the cloud's first points; pseudo points follow).
    pub refined_points: usize,
    pub validate: Option<ValidateStats>,
    pub compensate: Option<CompensateStats>,
    pub target_stats: Option<TargetStats>,
}

impl CacheKey for RefineKey {
    const KIND: &'static str = "refine";
    type Entry = RefineEntry;
    fn rebuild_command(&self, dir: &Path) -> String {
        format!(
            "hyperdet refine {} --out {}{} (with a --config whose [refine]{} match this key)",
            self.dataset.root.display(),
            dir.display(),
            if self.targets.is_some() {
                ""
            } else {
                " --no-targets"
            },
            if self.targets.is_some() {
                " and [targets]"
            } else {
                ""
            }
        )
    }
}

/// The refinement cache.
pub type RefineCache = Cache<RefineKey>;

/// A cache's `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest<K> {
    pub kind: String,
    pub manifest_version: u32,
    pub key: K,
    /// [`key_hash`] of `key`.
    pub key_hash: String,
    /// The split the builder was asked for (`None`: every keyframe).
    pub split: Option<String>,
    /// Sample tokens that have an entry.
    pub keyframes: Vec<String>,
    /// False while the builder runs (or after it was interrupted).
    pub complete: bool,
    pub entry_format: String,
    pub entry_format_version: u32,
}

/// The `meta` of an entry's cloud file.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct EntryMeta<E> {
    kind: String,
    key_hash: String,
    sample_token: String,
    info: E,
}

/// FNV-1a of a key's JSON (object keys sorted), 16 hex digits.
pub fn key_hash<K: Serialize>(key: &K) -> String {
    value_hash(&serde_json::to_value(key).expect("keys serialise"))
}

fn value_hash(v: &serde_json::Value) -> String {
    fnv1a_hex(v.to_string().as_bytes())
}

/// Why a cache could not be opened, read or written.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: no cache here (no manifest); build it with `{rebuild}`")]
    NoManifest { path: PathBuf, rebuild: String },
    #[error("{path}: unreadable cache manifest ({reason}); rebuild the cache with `{rebuild}`")]
    BadManifest {
        path: PathBuf,
        reason: String,
        rebuild: String,
    },
    #[error(
        "cache {dir} was built under key {found} but this run needs key {wanted} (differing: {diff}); rebuild it with `{rebuild}`"
    )]
    KeyMismatch {
        dir: PathBuf,
        found: String,
        wanted: String,
        diff: String,
        rebuild: String,
    },
    #[error("cache {dir} is unfinished (its builder was interrupted); rebuild it with `{rebuild}`")]
    Unfinished { dir: PathBuf, rebuild: String },
    #[error("cache entry {path} is unreadable: {source}; rebuild the cache with `{rebuild}`")]
    BadEntry {
        path: PathBuf,
        #[source]
        source: ContainerError,
        rebuild: String,
    },
    #[error(
        "cache {dir}: keyframe token {token:?} is not a plain file name (its entry would lie outside the cache)"
    )]
    BadToken { dir: PathBuf, token: String },
    #[error("cache entry {path}: {reason}; rebuild the cache with `{rebuild}`")]
    ForeignEntry {
        path: PathBuf,
        reason: String,
        rebuild: String,
    },
}

/// What a builder found where it was asked to build.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Previous {
    /// No cache yet.
    None,
    /// A cache of the same key: its readable entries are kept.
    SameKey,
    /// A cache that cannot be continued (another key, kind or manifest version, or an
    /// unreadable manifest): its entries are rewritten. The reason, for the user.
    Replaced(String),
}

/// An open cache directory.
#[derive(Debug, Clone)]
pub struct Cache<K: CacheKey> {
    dir: PathBuf,
    manifest: Manifest<K>,
    listed: HashSet<String>,
}

/// The top-level fields of two JSON objects that differ, `a.b = x vs y` style (at most four).
fn diff_fields(found: &serde_json::Value, wanted: &serde_json::Value) -> String {
    fn walk(p: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
        match (a, b) {
            (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
                let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
                keys.sort();
                keys.dedup();
                for k in keys {
                    let n = serde_json::Value::Null;
                    let q = if p.is_empty() {
                        k.clone()
                    } else {
                        format!("{p}.{k}")
                    };
                    walk(&q, x.get(k).unwrap_or(&n), y.get(k).unwrap_or(&n), out);
                }
            }
            _ if a != b => out.push(format!("{p} = {a} vs {b}")),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk("", found, wanted, &mut out);
    let n = out.len();
    out.truncate(4);
    if n > 4 {
        out.push(format!("and {} more", n - 4));
    }
    out.join(", ")
}

/// The fields `fields` of a key's JSON (all when `None`; then its [`value_hash`] is the
/// [`key_hash`]).
fn key_part<K: Serialize>(key: &K, fields: Option<&[&str]>) -> serde_json::Value {
    let v = serde_json::to_value(key).expect("keys serialise");
    match (fields, v) {
        (Some(f), serde_json::Value::Object(m)) => serde_json::Value::Object(
            m.into_iter()
                .filter(|(k, _)| f.contains(&k.as_str()))
                .collect(),
        ),
        (_, v) => v,
    }
}

/// Whether `token` names a file inside the cache directory: non-empty, not `.` or `..`, no
/// path separator or NUL (the datasets' tokens are hex strings; a manifest or dataset naming
/// `../x` must not make the cache read or write outside its directory).
fn plain_token(token: &str) -> bool {
    !token.is_empty() && token != "." && token != ".." && !token.contains(['/', '\\', '\0'])
}

fn check_token(dir: &Path, token: &str) -> Result<(), CacheError> {
    if plain_token(token) {
        Ok(())
    } else {
        Err(CacheError::BadToken {
            dir: dir.to_path_buf(),
            token: token.to_string(),
        })
    }
}

impl<K: CacheKey> Cache<K> {
    /// The manifest file of a cache directory.
    pub fn manifest_path(dir: &Path) -> PathBuf {
        dir.join(MANIFEST)
    }

    /// The entry file of one keyframe.
    pub fn entry_path(dir: &Path, sample_token: &str) -> PathBuf {
        dir.join(format!("{sample_token}.hdcl"))
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest<K> {
        &self.manifest
    }

    /// Whether the cache holds an entry for `sample_token`.
    pub fn contains(&self, sample_token: &str) -> bool {
        self.listed.contains(sample_token)
    }

    fn read_manifest(dir: &Path, rebuild: &str) -> Result<Manifest<K>, CacheError> {
        let path = Self::manifest_path(dir);
        let text = match std::fs::read(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(CacheError::NoManifest {
                    path,
                    rebuild: rebuild.into(),
                });
            }
            Err(source) => return Err(CacheError::Io { path, source }),
        };
        let bad = |reason: String| CacheError::BadManifest {
            path: path.clone(),
            reason,
            rebuild: rebuild.into(),
        };
        // Kind and version first, so that another kind or an older layout says so.
        let head: serde_json::Value =
            serde_json::from_slice(&text).map_err(|e| bad(e.to_string()))?;
        if head["kind"] != K::KIND {
            return Err(bad(format!(
                "kind {}, expected {:?}",
                head["kind"],
                K::KIND
            )));
        }
        if head["manifest_version"] != MANIFEST_VERSION {
            return Err(bad(format!(
                "manifest version {}, this build reads {MANIFEST_VERSION}",
                head["manifest_version"]
            )));
        }
        let m: Manifest<K> = serde_json::from_value(head).map_err(|e| bad(e.to_string()))?;
        if m.key_hash != key_hash(&m.key) {
            return Err(bad("key hash does not match its key".into()));
        }
        if let Some(t) = m.keyframes.iter().find(|t| !plain_token(t)) {
            return Err(bad(format!(
                "keyframe {t:?} is not a plain file name (its entry would lie outside the cache)"
            )));
        }
        Ok(m)
    }

    /// Opens a finished cache for reading, checking that its whole key equals `wanted`.
    pub fn open(dir: &Path, wanted: &K) -> Result<Self, CacheError> {
        Self::open_matching(dir, wanted, None)
    }

    /// Opens a finished cache for reading, checking the key's top-level `fields` (all when
    /// `None`) against `wanted`: a reader names what it depends on.
    pub fn open_matching(
        dir: &Path,
        wanted: &K,
        fields: Option<&[&str]>,
    ) -> Result<Self, CacheError> {
        let rebuild = wanted.rebuild_command(dir);
        let manifest = Self::read_manifest(dir, &rebuild)?;
        let (f, w) = (key_part(&manifest.key, fields), key_part(wanted, fields));
        if f != w {
            return Err(CacheError::KeyMismatch {
                dir: dir.to_path_buf(),
                found: value_hash(&f),
                wanted: value_hash(&w),
                diff: diff_fields(&f, &w),
                rebuild,
            });
        }
        if !manifest.complete {
            return Err(CacheError::Unfinished {
                dir: dir.to_path_buf(),
                rebuild,
            });
        }
        Ok(Self::from_manifest(dir, manifest))
    }

    fn from_manifest(dir: &Path, manifest: Manifest<K>) -> Self {
        Self {
            dir: dir.to_path_buf(),
            listed: manifest.keyframes.iter().cloned().collect(),
            manifest,
        }
    }

    fn write_manifest(&self) -> Result<(), CacheError> {
        let path = Self::manifest_path(&self.dir);
        let text = serde_json::to_string_pretty(&self.manifest).expect("manifest serialises");
        crate::atomic::write_atomic(&path, text.as_bytes())
            .map_err(|source| CacheError::Io { path, source })
    }

    /// Starts building (or continues) a cache of `key` in `dir` for `keyframes`: the manifest
    /// is written as unfinished; call [`Cache::finish`] when every entry is written. Entries of
    /// a previous cache of the same key are kept (and listed), those of another are rewritten
    /// by the builder (their key no longer matches).
    pub fn create(
        dir: &Path,
        key: &K,
        split: Option<&str>,
        keyframes: &[&str],
    ) -> Result<(Self, Previous), CacheError> {
        for t in keyframes {
            check_token(dir, t)?;
        }
        std::fs::create_dir_all(dir).map_err(|source| CacheError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let hash = key_hash(key);
        let mut listed: Vec<String> = keyframes.iter().map(|s| s.to_string()).collect();
        let previous = match Self::read_manifest(dir, "") {
            Err(CacheError::NoManifest { .. }) => Previous::None,
            Err(e) => Previous::Replaced(e.to_string()),
            Ok(m) if m.key_hash == hash => {
                // Keyframes the previous build listed stay listed: all of them when it was
                // finished, those whose entry reads back when it was interrupted (a build of
                // other keyframes killed before `finish` must not unlist finished ones).
                let complete = m.complete;
                let previous = Self::from_manifest(dir, m);
                let have: HashSet<&String> = listed.iter().collect();
                let extra: Vec<String> = previous
                    .manifest
                    .keyframes
                    .iter()
                    .filter(|k| !have.contains(k))
                    .filter(|k| complete || previous.read(k).is_ok())
                    .cloned()
                    .collect();
                listed.extend(extra);
                Previous::SameKey
            }
            Ok(m) => Previous::Replaced(format!(
                "built under key {} (differing: {})",
                m.key_hash,
                diff_fields(
                    &serde_json::to_value(&m.key).expect("keys serialise"),
                    &serde_json::to_value(key).expect("keys serialise")
                )
            )),
        };
        let manifest = Manifest {
            kind: K::KIND.into(),
            manifest_version: MANIFEST_VERSION,
            key: key.clone(),
            key_hash: hash,
            split: split.map(str::to_string),
            keyframes: listed,
            complete: false,
            entry_format: "hdcl".into(),
            entry_format_version: cloud_file::FORMAT_VERSION,
        };
        let cache = Self::from_manifest(dir, manifest);
        cache.write_manifest()?;
        Ok((cache, previous))
    }

    /// Marks the cache finished (readers refuse an unfinished one).
    pub fn finish(&mut self) -> Result<(), CacheError> {
        self.manifest.complete = true;
        self.write_manifest()
    }

    /// Writes the entry of `sample_token` atomically.
    pub fn write(
        &self,
        sample_token: &str,
        cloud: &HyperCloud,
        info: &K::Entry,
    ) -> Result<(), CacheError> {
        check_token(&self.dir, sample_token)?;
        let meta = EntryMeta {
            kind: K::KIND.to_string(),
            key_hash: self.manifest.key_hash.clone(),
            sample_token: sample_token.to_string(),
            info: info.clone(),
        };
        let path = Self::entry_path(&self.dir, sample_token);
        cloud_file::write(
            &path,
            cloud,
            &serde_json::to_value(&meta).expect("entry meta serialises"),
        )
        .map_err(|source| CacheError::BadEntry {
            path,
            source,
            rebuild: self.manifest.key.rebuild_command(&self.dir),
        })
    }

    /// Reads and checks the entry of `sample_token`: a missing, truncated or corrupt file, or
    /// one of another kind, key or keyframe, is an error naming the file.
    pub fn read(&self, sample_token: &str) -> Result<(HyperCloud, K::Entry), CacheError> {
        check_token(&self.dir, sample_token)?;
        let path = Self::entry_path(&self.dir, sample_token);
        let rebuild = || self.manifest.key.rebuild_command(&self.dir);
        let (cloud, meta) = cloud_file::read(&path).map_err(|source| CacheError::BadEntry {
            path: path.clone(),
            source,
            rebuild: rebuild(),
        })?;
        let foreign = |reason: String| CacheError::ForeignEntry {
            path: path.clone(),
            reason,
            rebuild: rebuild(),
        };
        let meta: EntryMeta<K::Entry> = serde_json::from_value(meta)
            .map_err(|e| foreign(format!("not an entry of this cache kind ({e})")))?;
        if meta.kind != K::KIND {
            return Err(foreign(format!(
                "a {:?} entry in a {:?} cache",
                meta.kind,
                K::KIND
            )));
        }
        if meta.key_hash != self.manifest.key_hash {
            return Err(foreign(format!(
                "written under key {}, the manifest says {}",
                meta.key_hash, self.manifest.key_hash
            )));
        }
        if meta.sample_token != sample_token {
            return Err(foreign(format!(
                "holds keyframe {}, not {sample_token}",
                meta.sample_token
            )));
        }
        Ok((cloud, meta.info))
    }

    /// Reads every listed entry; the number checked.
    pub fn verify(&self) -> Result<usize, CacheError> {
        for t in &self.manifest.keyframes {
            self.read(t)?;
        }
        Ok(self.manifest.keyframes.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::{HyperPoint, Origin, SweepInfo};
    use crate::geometry::Pose;

    fn key(window: f64) -> RefineKey {
        RefineKey {
            dataset: DatasetId {
                root: "/data/w".into(),
                version: "v1.0-mini".into(),
                tables: "00ff".into(),
            },
            refine: RefineConfig {
                window_s: window,
                ..RefineConfig::default()
            },
            targets: Some(TargetConfig::default()),
        }
    }

    fn cloud() -> HyperCloud {
        HyperCloud {
            timestamp: 5,
            channels: vec!["RADAR".into()],
            sweeps: vec![SweepInfo {
                channel: 0,
                timestamp: 5,
                dt: 0.0,
                key_from_sensor: Pose::identity(),
                velocity: [0.0; 3],
            }],
            points: vec![HyperPoint {
                xyz: [1.0, 2.0, 3.0],
                rcs: 4.0,
                v_d: 0.5,
                dt: 0.0,
                sweep: 0,
                origin: Origin::Measured,
            }],
        }
    }

    fn entry() -> RefineEntry {
        RefineEntry {
            scene: "s".into(),
            refined_points: 1,
            validate: None,
            compensate: None,
            target_stats: None,
        }
    }

    fn built(dir: &Path, k: &RefineKey) -> RefineCache {
        let (mut c, _) = RefineCache::create(dir, k, None, &["a", "b"]).unwrap();
        c.write("a", &cloud(), &entry()).unwrap();
        c.write("b", &cloud(), &entry()).unwrap();
        c.finish().unwrap();
        c
    }

    #[test]
    fn round_trips_and_checks_the_key() {
        let d = tempfile::tempdir().unwrap();
        built(d.path(), &key(0.5));
        let c = RefineCache::open(d.path(), &key(0.5)).unwrap();
        assert!(c.contains("a") && !c.contains("z"));
        assert_eq!(c.read("a").unwrap().0.points, cloud().points);
        assert_eq!(c.verify().unwrap(), 2);
        let e = RefineCache::open(d.path(), &key(0.3))
            .unwrap_err()
            .to_string();
        assert!(e.contains(&key_hash(&key(0.5))), "{e}");
        assert!(e.contains(&key_hash(&key(0.3))), "{e}");
        assert!(e.contains("refine.window_s = 0.5 vs 0.3"), "{e}");
        assert!(e.contains("hyperdet refine /data/w --out"), "{e}");
        // a reader of the measured points ignores the target parameters
        let mut k = key(0.5);
        k.targets = None;
        assert!(RefineCache::open(d.path(), &k).is_err());
        RefineCache::open_matching(d.path(), &k, Some(MEASURED_FIELDS)).unwrap();
    }

    #[test]
    fn corrupt_truncated_and_foreign_entries_are_errors_naming_the_file() {
        let d = tempfile::tempdir().unwrap();
        built(d.path(), &key(0.5));
        let c = RefineCache::open(d.path(), &key(0.5)).unwrap();
        let a = RefineCache::entry_path(d.path(), "a");
        let bytes = std::fs::read(&a).unwrap();
        std::fs::write(&a, &bytes[..bytes.len() - 3]).unwrap();
        let e = c.read("a").unwrap_err().to_string();
        assert!(
            e.contains(&a.display().to_string()) && e.contains("truncated or corrupt"),
            "{e}"
        );
        let mut flipped = bytes.clone();
        flipped[20] ^= 1;
        std::fs::write(&a, &flipped).unwrap();
        let e = c.read("a").unwrap_err().to_string();
        assert!(e.contains(&a.display().to_string()), "{e}");
        // b's file under a's name: another keyframe
        std::fs::copy(RefineCache::entry_path(d.path(), "b"), &a).unwrap();
        let e = c.read("a").unwrap_err().to_string();
        assert!(e.contains("holds keyframe b"), "{e}");
        std::fs::remove_file(&a).unwrap();
        assert!(c.read("a").unwrap_err().to_string().contains("a.hdcl"));
        assert!(c.verify().is_err());
    }

    #[test]
    fn unfinished_replaced_and_missing_caches() {
        let d = tempfile::tempdir().unwrap();
        let e = RefineCache::open(d.path(), &key(0.5)).unwrap_err();
        assert!(matches!(e, CacheError::NoManifest { .. }), "{e}");
        let (c, p) = RefineCache::create(d.path(), &key(0.5), None, &["a"]).unwrap();
        assert_eq!(p, Previous::None);
        c.write("a", &cloud(), &entry()).unwrap();
        let e = RefineCache::open(d.path(), &key(0.5)).unwrap_err();
        assert!(matches!(e, CacheError::Unfinished { .. }), "{e}");
        // same key: continued; another key: replaced, and old entries no longer read
        let (_, p) = RefineCache::create(d.path(), &key(0.5), None, &["a"]).unwrap();
        assert_eq!(p, Previous::SameKey);
        let (mut c, p) = RefineCache::create(d.path(), &key(0.4), None, &["a"]).unwrap();
        assert!(
            matches!(p, Previous::Replaced(ref r) if r.contains("window_s")),
            "{p:?}"
        );
        let e = c.read("a").unwrap_err().to_string();
        assert!(e.contains("written under key"), "{e}");
        c.finish().unwrap();
        std::fs::write(RefineCache::manifest_path(d.path()), b"{not json").unwrap();
        let e = RefineCache::open(d.path(), &key(0.4))
            .unwrap_err()
            .to_string();
        assert!(e.contains("manifest.json"), "{e}");
    }

    /// A finished build of keyframes a, b, then a build of c killed before `finish`, then
    /// the build of c again: a and b stay listed (their entries read back), c is added; an
    /// interrupted build's listed keyframe whose entry is missing is not carried over.
    #[test]
    fn an_interrupted_build_of_other_keyframes_keeps_the_finished_ones_listed() {
        let d = tempfile::tempdir().unwrap();
        built(d.path(), &key(0.5));
        {
            let (c, _) = RefineCache::create(d.path(), &key(0.5), None, &["c", "z"]).unwrap();
            c.write("c", &cloud(), &entry()).unwrap();
            // killed here: "z" never written, no finish
        }
        let (mut c, p) = RefineCache::create(d.path(), &key(0.5), None, &["c"]).unwrap();
        assert_eq!(p, Previous::SameKey);
        c.finish().unwrap();
        let c = RefineCache::open(d.path(), &key(0.5)).unwrap();
        for k in ["a", "b", "c"] {
            assert!(c.contains(k), "{k} unlisted");
        }
        assert!(!c.contains("z"), "a keyframe without an entry is listed");
        assert_eq!(c.verify().unwrap(), 3);
    }

    /// Found while writing the `cloud_cache` fuzz target (not a crash, so not something the
    /// fuzzer reports): a manifest (or a dataset) naming a keyframe `../x` made the cache read
    /// and verify (and a builder write) `<dir>/../x.hdcl`, outside the cache. Such tokens are
    /// now errors naming them, and nothing outside is touched.
    #[test]
    fn tokens_that_leave_the_directory_are_errors() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("cache");
        built(&dir, &key(0.5));
        let outside = d.path().join("x.hdcl");
        std::fs::copy(RefineCache::entry_path(&dir, "a"), &outside).unwrap();
        let manifest = RefineCache::manifest_path(&dir);
        let text = std::fs::read_to_string(&manifest).unwrap();
        for bad in ["../x", "..", "a/b", "a\\b", ""] {
            let crafted = text.replace("\"b\"", &serde_json::to_string(bad).unwrap());
            std::fs::write(&manifest, &crafted).unwrap();
            let e = RefineCache::open(&dir, &key(0.5)).unwrap_err();
            assert!(matches!(e, CacheError::BadManifest { .. }), "{bad:?}: {e}");
            let msg = e.to_string();
            assert!(
                msg.contains("manifest.json") && msg.contains("not a plain file name"),
                "{msg}"
            );
        }
        std::fs::write(&manifest, &text).unwrap();
        let c = RefineCache::open(&dir, &key(0.5)).unwrap();
        for bad in ["../x", "a/../../x", ".."] {
            assert!(
                matches!(c.read(bad), Err(CacheError::BadToken { .. })),
                "{bad}"
            );
            assert!(matches!(
                c.write(bad, &cloud(), &entry()),
                Err(CacheError::BadToken { .. })
            ));
        }
        let e = RefineCache::create(&d.path().join("new"), &key(0.5), None, &["a", "../x"])
            .unwrap_err();
        assert!(e.to_string().contains("\"../x\""), "{e}");
        assert!(!d.path().join("new").exists());
    }
}
