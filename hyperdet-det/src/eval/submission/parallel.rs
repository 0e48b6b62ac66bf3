//! Reading a large submission in parallel: the `results` members cut into runs at sample
//! boundaries, each run parsed in place by the hand-written reader ([`super::fast`]) or, where
//! it declines, by serde ([`parse_members_serde`]); and UTF-8 validation in pieces. Whenever
//! anything does not fit, the caller parses the file in one piece, so results and errors are
//! those of a plain sequential parse.

use super::fast;
use super::serde_reader::{
    Converted, ParsedSubmission, RawSubmission, is_json_ws, parse_members_serde,
};
use rayon::prelude::*;

/// Files below this size are read as one run.
pub(super) const PARALLEL_MIN_BYTES: usize = 1 << 20;

/// The parallel fast path for the usual layout `{..., "results": {<members>}}` (`results` the
/// last key, as the devkits and our writer put it): the text before `"results"` is parsed with
/// an empty `results` object (this also proves that the first `"results"` is the top-level key),
/// and the members are cut into runs at sample boundaries (`}]` or `[]`, then `,` and a key)
/// that are parsed in parallel, in place, samples converted as they are read: by the
/// hand-written reader of [`super::fast`], or where it declines, by serde
/// ([`parse_members_serde`]). A cut at any other place, inside a string or a box, leaves a run
/// with an unclosed string, array or object, which fails to parse; so when every run parses
/// (and no token repeats) the result is exactly the one piece's. Small files, and any file
/// without a second thread, are one run. Returns `None` whenever anything does not fit; the
/// caller then parses in one piece.
pub(super) fn parse_in_parallel(text: &str) -> Option<ParsedSubmission> {
    let threads = rayon::current_num_threads();
    let b = text.as_bytes();
    let skip_ws = |mut i: usize| {
        while i < b.len() && is_json_ws(b[i]) {
            i += 1;
        }
        i
    };
    let key = text.find("\"results\"")?;
    let colon = skip_ws(key + "\"results\"".len());
    if b.get(colon) != Some(&b':') {
        return None;
    }
    let open = skip_ws(colon + 1);
    if b.get(open) != Some(&b'{') {
        return None;
    }
    // JSON's whitespace only (space, tab, LF, CR): `str::trim_end` and `is_ascii_whitespace`
    // also take a form feed, which let this path accept files serde refuses (found by the
    // `submission` fuzz target).
    let json_ws = |c: char| c.is_ascii() && is_json_ws(c as u8);
    let outer = text
        .trim_end_matches(json_ws)
        .strip_suffix('}')?
        .trim_end_matches(json_ws);
    let close = outer.len().checked_sub(1)?;
    if b.get(close) != Some(&b'}') || close <= open {
        return None;
    }
    let head: RawSubmission =
        serde_json::from_str(&format!("{}\"results\": {{}}}}", &text[..key])).ok()?;
    if !head.results.is_empty() {
        return None;
    }
    let body = &text[open + 1..close];
    let bb = body.as_bytes();
    // A cut is the index of the `,` that follows a sample's closing `]`.
    let boundary_after = |from: usize| -> Option<usize> {
        let mut i = from;
        while let Some(k) = bb[i..].iter().position(|&c| c == b']') {
            let j = i + k;
            let before = bb[..j].iter().rposition(|&c| !is_json_ws(c));
            let comma = (j + 1..bb.len()).find(|&m| !is_json_ws(bb[m]));
            if let (Some(p), Some(c)) = (before, comma)
                && matches!(bb[p], b'}' | b'[')
                && bb[c] == b','
                && (c + 1..bb.len())
                    .find(|&m| !is_json_ws(bb[m]))
                    .is_some_and(|m| bb[m] == b'"')
            {
                return Some(c);
            }
            i = j + 1;
        }
        None
    };
    let pieces = if text.len() < PARALLEL_MIN_BYTES || threads < 2 {
        1
    } else {
        threads * 4
    };
    let mut cuts = Vec::with_capacity(pieces);
    for k in 1..pieces {
        let from = (body.len() * k / pieces).max(cuts.last().map_or(0, |&c: &usize| c + 1));
        if from >= body.len() {
            break;
        }
        match boundary_after(from) {
            Some(c) => cuts.push(c),
            None => break,
        }
    }
    let mut runs = Vec::with_capacity(cuts.len() + 1);
    let mut start = 0;
    for &c in &cuts {
        runs.push(&body[start..c]);
        start = c + 1;
    }
    runs.push(&body[start..]);
    let parsed: Vec<Option<Vec<(String, Converted)>>> = runs
        .par_iter()
        .map(|r| fast::parse_members(r).or_else(|| parse_members_serde(r)))
        .collect();
    let mut results = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for run in parsed {
        for (token, sample) in run? {
            if !seen.insert(token) {
                return None;
            }
            results.push(sample);
        }
    }
    Some(ParsedSubmission {
        meta: head.meta,
        results,
    })
}

/// `std::str::from_utf8` (`None` where it fails), validating large texts in pieces in
/// parallel: each piece starts at an ASCII byte, which is always a character boundary, so the
/// text is valid exactly when every piece is.
pub(super) fn utf8_in_parallel(bytes: &[u8]) -> Option<&str> {
    utf8_in_pieces(bytes, 4 << 20)
}

pub(super) fn utf8_in_pieces(bytes: &[u8], piece: usize) -> Option<&str> {
    if bytes.len() < 2 * piece {
        return std::str::from_utf8(bytes).ok();
    }
    let mut cuts = vec![0];
    let mut at = piece;
    while at < bytes.len() {
        // The next ASCII byte at or after `at` (UTF-8 text has one within 4 bytes).
        match bytes[at..].iter().position(|&b| b < 0x80) {
            Some(k) => cuts.push(at + k),
            None => break,
        }
        at = cuts[cuts.len() - 1] + piece;
    }
    cuts.push(bytes.len());
    let valid = cuts
        .par_windows(2)
        .all(|w| std::str::from_utf8(&bytes[w[0]..w[1]]).is_ok());
    // SAFETY: every piece is valid UTF-8 and every cut is at an ASCII byte (a character
    // boundary), so the concatenation, `bytes`, is valid UTF-8.
    valid.then(|| unsafe { std::str::from_utf8_unchecked(bytes) })
}
