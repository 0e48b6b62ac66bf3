//! LZF (Marc Lehmann's liblzf format, what PCL's `binary_compressed` PCD files hold), written
//! here rather than taken from the `lzf` crate: its 1.0 compressor indexes past its output
//! buffer on some inputs (a panic found by `round_trip_every_encoding`), and bad input must
//! give an error, never a panic.
//!
//! A stream is a sequence of
//! - literal runs: a control byte `c < 32`, then `c + 1` bytes copied as they are;
//! - back references: a control byte `c >= 32` with length `l = c >> 5` (when 7, a further
//!   byte is added) and the offset's high 5 bits, then the offset's low byte: copy `l + 2`
//!   bytes starting `offset + 1` bytes back in the output (the copy may overlap itself).

/// Longest back reference (`7 + 255 + 2` bytes) and farthest offset (13 bits).
const MAX_REF: usize = 264;
const MAX_OFF: usize = 1 << 13;
const HASH_BITS: u32 = 14;

fn hash(b: &[u8]) -> usize {
    let v = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
    (v.wrapping_mul(2_654_435_761) >> (32 - HASH_BITS)) as usize
}

/// Appends `lit` as literal runs of at most 32 bytes.
fn literals(out: &mut Vec<u8>, lit: &[u8]) {
    for run in lit.chunks(32) {
        out.push((run.len() - 1) as u8);
        out.extend_from_slice(run);
    }
}

/// An LZF stream of `input` (always valid; incompressible input grows by 1/32).
pub fn compress(input: &[u8]) -> Vec<u8> {
    let n = input.len();
    let mut out = Vec::with_capacity(n / 2 + n / 32 + 2);
    // Last position + 1 of each 3-byte hash (0: none).
    let mut table = vec![0usize; 1 << HASH_BITS];
    let (mut i, mut lit_start) = (0usize, 0usize);
    while i + 3 <= n {
        let h = hash(&input[i..]);
        let candidate = table[h];
        table[h] = i + 1;
        if candidate > 0 {
            let r = candidate - 1;
            let off = i - r - 1;
            if off < MAX_OFF && input[r..r + 3] == input[i..i + 3] {
                let max = (n - i).min(MAX_REF);
                let mut len = 3;
                while len < max && input[r + len] == input[i + len] {
                    len += 1;
                }
                literals(&mut out, &input[lit_start..i]);
                let l = len - 2;
                let high = (off >> 8) as u8;
                if l < 7 {
                    out.push(high | ((l as u8) << 5));
                } else {
                    out.push(high | (7 << 5));
                    out.push((l - 7) as u8);
                }
                out.push(off as u8);
                // Index the positions inside the match too (better later matches).
                for j in i + 1..(i + len).min(n.saturating_sub(2)) {
                    table[hash(&input[j..])] = j + 1;
                }
                i += len;
                lit_start = i;
                continue;
            }
        }
        i += 1;
    }
    literals(&mut out, &input[lit_start..]);
    out
}

/// Decodes an LZF stream that must give exactly `expected` bytes; the error says what is
/// wrong with the stream.
pub fn decompress(input: &[u8], expected: usize) -> Result<Vec<u8>, String> {
    let mut out: Vec<u8> = Vec::with_capacity(expected);
    let mut p = 0;
    while p < input.len() {
        let c = usize::from(input[p]);
        p += 1;
        if c < 32 {
            let len = c + 1;
            let Some(run) = input.get(p..p + len) else {
                return Err(format!(
                    "literal run of {len} bytes at byte {} is cut off",
                    p - 1
                ));
            };
            if out.len() + len > expected {
                return Err(format!("stream decodes to more than {expected} bytes"));
            }
            out.extend_from_slice(run);
            p += len;
        } else {
            let mut len = c >> 5;
            if len == 7 {
                let Some(&more) = input.get(p) else {
                    return Err("back reference length byte missing at the end".into());
                };
                len += usize::from(more);
                p += 1;
            }
            let Some(&low) = input.get(p) else {
                return Err("back reference offset byte missing at the end".into());
            };
            p += 1;
            let back = (((c & 0x1f) << 8) | usize::from(low)) + 1;
            len += 2;
            if back > out.len() {
                return Err(format!(
                    "back reference {back} bytes back with only {} bytes decoded",
                    out.len()
                ));
            }
            if out.len() + len > expected {
                return Err(format!("stream decodes to more than {expected} bytes"));
            }
            let start = out.len() - back;
            for k in 0..len {
                let b = out[start + k];
                out.push(b);
            }
        }
    }
    if out.len() != expected {
        return Err(format!(
            "stream decodes to {} bytes, expected {expected}",
            out.len()
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Streams assembled by hand from the format's definition.
    #[test]
    fn decodes_hand_made_streams() {
        // "abc" literal, then a reference 3 back, length 5 (overlapping copy).
        let s = [2, b'a', b'b', b'c', (3 << 5), 2];
        assert_eq!(decompress(&s, 8).unwrap(), b"abcabcab");
        // A long reference: length byte 7 + 10, offset 0 (repeat the last byte).
        let s = [0, b'x', 7 << 5, 10, 0];
        assert_eq!(decompress(&s, 1 + 19).unwrap(), vec![b'x'; 20]);
        assert!(decompress(&s, 19).is_err());
        assert!(decompress(&s, 21).is_err());
        // Reference before anything was decoded, cut-off runs, missing bytes.
        assert!(decompress(&[1 << 5, 0], 3).is_err());
        assert!(decompress(&[5, b'a'], 6).is_err());
        assert!(decompress(&[0, b'a', 7 << 5], 10).is_err());
        assert!(decompress(&[0, b'a', 1 << 5], 4).is_err());
        assert_eq!(decompress(&[], 0).unwrap(), Vec::<u8>::new());
    }

    #[test]
    fn round_trips_and_compresses_repetitive_data() {
        let mut cases: Vec<Vec<u8>> = vec![
            vec![],
            vec![7],
            vec![1, 2],
            b"abcabcabcabc".to_vec(),
            vec![0; 100_000],
            (0..70_000u32).map(|i| (i % 251) as u8).collect(),
            (0..20_000u32)
                .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
                .collect(),
        ];
        // Float columns like a PCD's (repeated high bytes).
        cases.push(
            (0..5000)
                .flat_map(|i| (i as f32 * 0.01).to_le_bytes())
                .collect(),
        );
        for (k, c) in cases.iter().enumerate() {
            let z = compress(c);
            assert_eq!(decompress(&z, c.len()).unwrap(), *c, "case {k}");
        }
        assert!(compress(&cases[4]).len() < 2000);
    }

    /// Interchange with the reference implementation's port (the `lzf` crate): each side
    /// reads the other's streams (on inputs its compressor handles).
    #[test]
    fn interchanges_with_the_lzf_crate() {
        let inputs: Vec<Vec<u8>> = vec![
            b"hello hello hello hello, world world world".to_vec(),
            (0..50_000u32).map(|i| ((i / 7) % 13) as u8).collect(),
            (0..8000).flat_map(|i| (i as f32).to_le_bytes()).collect(),
        ];
        for c in &inputs {
            let ours = compress(c);
            assert_eq!(lzf::decompress(&ours, c.len()).unwrap(), *c);
            let theirs = lzf::compress(c).unwrap();
            assert_eq!(decompress(&theirs, c.len()).unwrap(), *c);
        }
    }
}
