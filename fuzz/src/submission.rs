//! Fuzzes the submission reader (`hyperdet-det`'s `eval::submission`). The oracle is that its
//! two readers agree: the hand-written reader of `results` members (where it answers) gives
//! what serde gives, and a whole file read through `Submission::from_json_str` (fast paths
//! first) gives the submission, or the error, of one sequential serde parse.
//!
//! The first byte picks the case: even, the rest is a run of `results` members; odd, a whole
//! file. Inputs that are not UTF-8 are skipped (the file reader refuses them before parsing).

use hyperdet_det::eval::submission::fuzzing::{members, whole};

/// One input of the `submission` target (`fuzz/fuzz_targets/submission.rs`).
pub fn run(data: &[u8]) {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let Ok(text) = std::str::from_utf8(rest) else {
        return;
    };
    if mode & 1 == 0 {
        let (fast, serde) = members(text);
        if let Some(fast) = fast {
            assert_eq!(fast, serde, "fast and serde readers differ on {text:?}");
        }
    } else {
        let (ours, serde) = whole(text);
        assert_eq!(ours, serde, "from_json_str and serde differ on {text:?}");
    }
}
