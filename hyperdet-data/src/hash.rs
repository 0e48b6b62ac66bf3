//! FNV-1a (64-bit), the project's one non-cryptographic hash: file checksums of the binary
//! container, cache and config keys, fixture fingerprints and synthetic tokens.
//!
//! FNV-1a: `h <- (h ^ x) * prime` per input word `x`, from the offset basis. The standard
//! parameters (basis `0xcbf29ce484222325`, prime `0x100000001b3`, one byte per word) are
//! [`Fnv1a::new`]; [`Fnv1a::with_params`] exists for the synthetic world's second token hash,
//! which was defined with another basis and prime (its tokens must not change).

/// Offset basis of 64-bit FNV-1a.
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
/// Prime of 64-bit FNV-1a.
pub const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

/// A streaming FNV-1a hasher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Fnv1a {
    state: u64,
    prime: u64,
}

impl Default for Fnv1a {
    fn default() -> Self {
        Self::new()
    }
}

impl Fnv1a {
    /// The standard 64-bit FNV-1a.
    pub fn new() -> Self {
        Self::with_params(FNV_OFFSET, FNV_PRIME)
    }

    /// The same recurrence from another basis and prime.
    pub fn with_params(basis: u64, prime: u64) -> Self {
        Self {
            state: basis,
            prime,
        }
    }

    /// One input word: `h <- (h ^ x) * prime`.
    pub fn mix(&mut self, x: u64) {
        self.state = (self.state ^ x).wrapping_mul(self.prime);
    }

    /// Every byte of `bytes`, one word each.
    pub fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.mix(u64::from(b));
        }
    }

    pub fn finish(&self) -> u64 {
        self.state
    }
}

/// Standard 64-bit FNV-1a of `bytes`.
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h = Fnv1a::new();
    h.write(bytes);
    h.finish()
}

/// [`fnv1a`] as 16 lowercase hex digits (the form keys are written in).
pub fn fnv1a_hex(bytes: &[u8]) -> String {
    format!("{:016x}", fnv1a(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Published FNV-1a 64 test vectors (Fowler, Noll, Vo: "FNV test suite").
    #[test]
    fn reference_vectors() {
        assert_eq!(fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a(b"foobar"), 0x8594_4171_f739_67e8);
        let mut h = Fnv1a::new();
        h.write(b"foo");
        h.write(b"bar");
        assert_eq!(h.finish(), fnv1a(b"foobar"));
        assert_eq!(fnv1a_hex(b"a"), "af63dc4c8601ec8c");
    }
}
