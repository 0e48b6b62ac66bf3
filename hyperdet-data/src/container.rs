//! The project's one binary file container: the refinement cache's cloud files
//! ([`crate::cloud_file`], magic `HDCL`) and training checkpoints (`hyperdet-train`'s
//! `run::checkpoint`, magic `HDCK`) are both this layout with their own magic, version, header
//! type and payload.
//!
//! Layout, little-endian:
//! `magic` (4 bytes), format version `u32`, header length `u32`, the header (JSON), the
//! payload (opaque bytes, whose layout the header describes), and an FNV-1a 64 checksum
//! ([`crate::hash::fnv1a`]) of everything before it. Files are written atomically
//! ([`crate::atomic`]). On read, every length taken from the file is checked before it is used
//! (`checked_add`, against the file's size), so a truncated, corrupt, foreign or crafted file is
//! an error naming the file, never a panic or a huge allocation.

use crate::hash::fnv1a;
use std::path::{Path, PathBuf};

/// Bytes before the header: magic, version, header length.
const PREFIX: usize = 12;
/// Bytes of the trailing checksum.
const CHECKSUM: usize = 8;

/// What kind of file a container is: its magic and the one version this build reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Kind {
    pub magic: [u8; 4],
    pub version: u32,
    /// Human name used in errors ("cloud file", "checkpoint").
    pub name: &'static str,
}

/// Why a container could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum ContainerError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a HyperDet {what} (bad magic)")]
    BadMagic { path: PathBuf, what: &'static str },
    #[error(
        "{path}: {what} format version {found}, this build reads {expected} (written by another build: rebuild it)"
    )]
    Version {
        path: PathBuf,
        what: &'static str,
        found: u32,
        expected: u32,
    },
    #[error("{path}: truncated ({len} bytes, expected {expected})")]
    Truncated {
        path: PathBuf,
        len: usize,
        expected: usize,
    },
    #[error("{path}: header length {header} past the end of the file ({len} bytes)")]
    HeaderPastEnd {
        path: PathBuf,
        header: u64,
        len: usize,
    },
    #[error("{path}: checksum mismatch (truncated or corrupt file)")]
    Checksum { path: PathBuf },
    #[error("{path}: invalid content: {reason}")]
    Invalid { path: PathBuf, reason: String },
}

impl ContainerError {
    /// The file the error is about.
    pub fn path(&self) -> &Path {
        match self {
            Self::Io { path, .. }
            | Self::BadMagic { path, .. }
            | Self::Version { path, .. }
            | Self::Truncated { path, .. }
            | Self::HeaderPastEnd { path, .. }
            | Self::Checksum { path }
            | Self::Invalid { path, .. } => path,
        }
    }
}

/// Serialises `header` and `payload` into a container of `kind`.
pub fn encode<H: serde::Serialize>(
    kind: Kind,
    header: &H,
    payload: &[u8],
) -> Result<Vec<u8>, serde_json::Error> {
    let h = serde_json::to_vec(header)?;
    let hlen = u32::try_from(h.len()).map_err(|_| {
        <serde_json::Error as serde::ser::Error>::custom("header longer than 4 GiB")
    })?;
    let mut out = Vec::with_capacity(PREFIX + h.len() + payload.len() + CHECKSUM);
    out.extend_from_slice(&kind.magic);
    out.extend_from_slice(&kind.version.to_le_bytes());
    out.extend_from_slice(&hlen.to_le_bytes());
    out.extend_from_slice(&h);
    out.extend_from_slice(payload);
    let sum = fnv1a(&out);
    out.extend_from_slice(&sum.to_le_bytes());
    Ok(out)
}

/// Parses a container of `kind`: its header and a view of its payload. `path` names the source
/// in errors. Checks, in order: length, magic, version, header length, checksum, header JSON.
pub fn decode<'a, H: serde::de::DeserializeOwned>(
    kind: Kind,
    bytes: &'a [u8],
    path: &Path,
) -> Result<(H, &'a [u8]), ContainerError> {
    let p = || path.to_path_buf();
    let trunc = |expected: usize| ContainerError::Truncated {
        path: p(),
        len: bytes.len(),
        expected,
    };
    if bytes.len() < PREFIX {
        return Err(trunc(PREFIX + CHECKSUM));
    }
    if bytes[0..4] != kind.magic {
        return Err(ContainerError::BadMagic {
            path: p(),
            what: kind.name,
        });
    }
    let version = u32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes"));
    if version != kind.version {
        return Err(ContainerError::Version {
            path: p(),
            what: kind.name,
            found: version,
            expected: kind.version,
        });
    }
    let hlen = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    let body = usize::try_from(hlen)
        .ok()
        .and_then(|h| h.checked_add(PREFIX))
        .filter(|&b| b.checked_add(CHECKSUM).is_some_and(|e| e <= bytes.len()))
        .ok_or(ContainerError::HeaderPastEnd {
            path: p(),
            header: u64::from(hlen),
            len: bytes.len(),
        })?;
    let end = bytes.len() - CHECKSUM;
    let stored = u64::from_le_bytes(bytes[end..].try_into().expect("8 bytes"));
    if fnv1a(&bytes[..end]) != stored {
        return Err(ContainerError::Checksum { path: p() });
    }
    let header: H =
        serde_json::from_slice(&bytes[PREFIX..body]).map_err(|e| ContainerError::Invalid {
            path: p(),
            reason: format!("header: {e}"),
        })?;
    Ok((header, &bytes[body..end]))
}

/// Writes a container atomically (temporary file, sync, rename; the parent is created).
pub fn write<H: serde::Serialize>(
    path: &Path,
    kind: Kind,
    header: &H,
    payload: &[u8],
) -> Result<(), ContainerError> {
    let bytes = encode(kind, header, payload).map_err(|e| ContainerError::Invalid {
        path: path.to_path_buf(),
        reason: format!("header: {e}"),
    })?;
    crate::atomic::write_atomic(path, &bytes).map_err(|source| ContainerError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Reads a whole file (for [`decode`]), the error naming it.
pub fn read_bytes(path: &Path) -> Result<Vec<u8>, ContainerError> {
    std::fs::read(path).map_err(|source| ContainerError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// A cursor over a payload whose every take is bounds-checked: the layouts in headers come
/// from files, so a count that does not fit the payload is an error, not a slice panic.
pub struct Reader<'a> {
    rest: &'a [u8],
    path: &'a Path,
}

impl<'a> Reader<'a> {
    pub fn new(payload: &'a [u8], path: &'a Path) -> Self {
        Self {
            rest: payload,
            path,
        }
    }

    fn short(&self, what: &str, need: Option<usize>) -> ContainerError {
        ContainerError::Invalid {
            path: self.path.to_path_buf(),
            reason: match need {
                Some(n) => format!(
                    "{what}: payload has {} bytes left, the header says {n}",
                    self.rest.len()
                ),
                None => format!("{what}: the header's length overflows"),
            },
        }
    }

    /// The next `n` bytes.
    pub fn bytes(&mut self, n: usize, what: &str) -> Result<&'a [u8], ContainerError> {
        if self.rest.len() < n {
            return Err(self.short(what, Some(n)));
        }
        let (a, b) = self.rest.split_at(n);
        self.rest = b;
        Ok(a)
    }

    /// The next `n` little-endian `f32`s.
    pub fn f32s(&mut self, n: usize, what: &str) -> Result<Vec<f32>, ContainerError> {
        let len = n.checked_mul(4).ok_or_else(|| self.short(what, None))?;
        Ok(self
            .bytes(len, what)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }

    /// The next `n` little-endian `u32`s.
    pub fn u32s(&mut self, n: usize, what: &str) -> Result<Vec<u32>, ContainerError> {
        let len = n.checked_mul(4).ok_or_else(|| self.short(what, None))?;
        Ok(self
            .bytes(len, what)?
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }

    /// An error unless the payload is used up exactly.
    pub fn finish(self) -> Result<(), ContainerError> {
        if self.rest.is_empty() {
            Ok(())
        } else {
            Err(ContainerError::Invalid {
                path: self.path.to_path_buf(),
                reason: format!("{} bytes after the data", self.rest.len()),
            })
        }
    }
}

/// Appends little-endian `f32`s to a payload.
pub fn put_f32s(out: &mut Vec<u8>, values: &[f32]) {
    out.reserve(values.len() * 4);
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Kind = Kind {
        magic: *b"TEST",
        version: 3,
        name: "test file",
    };

    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    struct H {
        n: usize,
        name: String,
    }

    fn sample() -> Vec<u8> {
        let h = H {
            n: 3,
            name: "x".into(),
        };
        encode(K, &h, &[1, 2, 3, 4, 5]).unwrap()
    }

    #[test]
    fn round_trips_and_lays_out_as_documented() {
        let b = sample();
        assert_eq!(&b[0..4], b"TEST");
        assert_eq!(u32::from_le_bytes(b[4..8].try_into().unwrap()), 3);
        let hlen = u32::from_le_bytes(b[8..12].try_into().unwrap()) as usize;
        assert_eq!(&b[12..12 + hlen], br#"{"n":3,"name":"x"}"#);
        assert_eq!(&b[12 + hlen..b.len() - 8], &[1, 2, 3, 4, 5]);
        let sum = u64::from_le_bytes(b[b.len() - 8..].try_into().unwrap());
        assert_eq!(sum, fnv1a(&b[..b.len() - 8]));
        let (h, p): (H, _) = decode(K, &b, Path::new("f")).unwrap();
        assert_eq!(h.n, 3);
        assert_eq!(p, &[1, 2, 3, 4, 5]);
    }

    #[test]
    fn every_truncation_and_flipped_byte_is_an_error() {
        let b = sample();
        for len in 0..b.len() {
            assert!(decode::<H>(K, &b[..len], Path::new("t")).is_err(), "{len}");
        }
        for i in 0..b.len() {
            let mut c = b.clone();
            c[i] ^= 0x21;
            assert!(decode::<H>(K, &c, Path::new("t")).is_err(), "byte {i}");
        }
        let e = decode::<H>(K, b"nope-not-a-container", Path::new("/a/b.x")).unwrap_err();
        assert!(matches!(e, ContainerError::BadMagic { .. }));
        assert!(e.to_string().contains("/a/b.x"), "{e}");
        let mut c = b.clone();
        c[4] = 9;
        assert!(matches!(
            decode::<H>(K, &c, Path::new("t")),
            Err(ContainerError::Version { found: 9, .. })
        ));
    }

    /// A crafted header length (u32::MAX, and every length past the end) with a valid
    /// checksum is an error, not a wrapped index or panic.
    #[test]
    fn crafted_huge_header_length_is_an_error() {
        for hlen in [u32::MAX, u32::MAX - 11, 1 << 31, 1000] {
            let mut c = Vec::new();
            c.extend_from_slice(b"TEST");
            c.extend_from_slice(&3u32.to_le_bytes());
            c.extend_from_slice(&hlen.to_le_bytes());
            c.extend_from_slice(b"{}");
            let sum = fnv1a(&c);
            c.extend_from_slice(&sum.to_le_bytes());
            let e = decode::<serde_json::Value>(K, &c, Path::new("/c/k")).unwrap_err();
            assert!(matches!(e, ContainerError::HeaderPastEnd { .. }), "{e}");
            assert!(e.to_string().contains("/c/k"));
        }
    }

    #[test]
    fn reader_checks_every_count() {
        let data = [0u8; 10];
        let mut r = Reader::new(&data, Path::new("r"));
        assert_eq!(r.f32s(2, "a").unwrap(), vec![0.0, 0.0]);
        assert!(r.f32s(usize::MAX, "b").is_err());
        assert!(r.f32s(1, "c").is_err());
        assert!(r.u32s(usize::MAX / 2, "d").is_err());
        assert_eq!(r.bytes(2, "e").unwrap(), &[0, 0]);
        r.finish().unwrap();
    }
}
