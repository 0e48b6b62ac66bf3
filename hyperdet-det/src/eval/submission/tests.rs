//! Tests of the submission reader and writer as a whole: the parallel, hand-written and serde
//! readers give one result, errors are typed and named.

use super::super::boxes::EvalBox;
use super::parallel::{PARALLEL_MIN_BYTES, parse_in_parallel, utf8_in_pieces};
use super::serde_reader::{Converted, parse_members_serde, python_literals_to_json};
use super::*;

const ONE: &str = r#"{"meta": {"use_camera": false, "use_lidar": false, "use_radar": true,
    "use_map": false, "use_external": false, "note": "x"},
  "results": {"b": [], "a": [{"sample_token": "a", "translation": [1, 2, 3],
    "size": [2, 4, 1.5], "rotation": [1, 0, 0, 0], "velocity": [NaN, 0.5],
    "detection_name": "car", "detection_score": 0.5, "attribute_name": "vehicle.moving",
    "ego_translation": [0, 0, 0], "extra": "ignored"}]}}"#;

/// Validation in pieces agrees with `std::str::from_utf8` on valid text of mixed widths
/// (cuts fall inside characters), on every kind of damage at every offset near a cut, and
/// on text without ASCII bytes.
#[test]
fn utf8_in_pieces_agrees_with_from_utf8() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let chars = ['a', '"', 'é', 'ß', '€', '中', '😀', '\n'];
    for round in 0..300 {
        let n = rng.random_range(0..200);
        let text: String = (0..n)
            .map(|_| chars[rng.random_range(0..chars.len())])
            .collect();
        let mut bytes = text.clone().into_bytes();
        if round % 3 != 0 && !bytes.is_empty() {
            let k = rng.random_range(0..bytes.len());
            bytes[k] = [0x80, 0xC0, 0xE2, 0xF0, 0xFF, b'x'][rng.random_range(0..6)];
        }
        if round % 7 == 0 {
            bytes.truncate(rng.random_range(0..=bytes.len()));
        }
        let piece = rng.random_range(1..9);
        assert_eq!(
            utf8_in_pieces(&bytes, piece),
            std::str::from_utf8(&bytes).ok(),
            "round {round}, piece {piece}"
        );
    }
    let no_ascii = "中".repeat(100);
    assert_eq!(
        utf8_in_pieces(no_ascii.as_bytes(), 4),
        Some(no_ascii.as_str())
    );
}

#[test]
fn reads_python_json_in_order_with_nan() {
    let s = Submission::from_json_str(ONE, "one").unwrap();
    assert!(s.meta.use_radar && !s.meta.use_lidar);
    assert_eq!(s.meta.extra["note"], "x");
    assert_eq!(
        s.results.sample_tokens().collect::<Vec<_>>(),
        vec!["b", "a"]
    );
    let b = &s.results.get("a")[0];
    assert!(b.velocity[0].is_nan() && b.velocity[1] == 0.5);
    assert_eq!(b.num_pts, -1);
    s.validate(&DetectionConfig::truckscenes_cvpr_2024())
        .unwrap();
    // Round trip through our writer.
    let back = Submission::from_json_str(&s.to_json_string(), "back").unwrap();
    assert_eq!(
        back.results.sample_tokens().collect::<Vec<_>>(),
        vec!["b", "a"]
    );
    let c = &back.results.get("a")[0];
    assert!(c.velocity[0].is_nan());
    assert_eq!(
        (c.translation, c.detection_score),
        (b.translation, b.detection_score)
    );
}

#[test]
fn structural_errors_are_typed() {
    let e = Submission::from_json_str(r#"{"results": {}}"#, "f.json").unwrap_err();
    assert!(
        matches!(e, EvalError::Json { .. }) && e.to_string().contains("meta"),
        "{e}"
    );
    let dup = r#"{"meta": {}, "results": {"a": [], "a": []}}"#;
    assert!(Submission::from_json_str(dup, "d").is_err());
    let short = ONE.replace("[1, 2, 3]", "[1, 2]");
    let e = Submission::from_json_str(&short, "s").unwrap_err();
    assert!(
        matches!(
            e,
            EvalError::BadLength {
                field: "translation",
                ..
            }
        ),
        "{e}"
    );
    let moved = ONE.replace(r#""sample_token": "a""#, r#""sample_token": "b""#);
    let e = Submission::from_json_str(&moved, "m").unwrap_err();
    assert!(matches!(e, EvalError::TokenMismatch { .. }), "{e}");
    let inf = ONE.replace("0.5, \"attr", "Infinity, \"attr");
    let e = Submission::from_json_str(&inf, "i").unwrap_err();
    assert!(matches!(e, EvalError::Json { .. }), "{e}");
}

#[test]
fn value_errors_name_sample_and_field() {
    let cfg = DetectionConfig::truckscenes_cvpr_2024();
    let nan_score = ONE.replace("\"detection_score\": 0.5", "\"detection_score\": NaN");
    let e = Submission::from_json_str(&nan_score, "n")
        .unwrap()
        .validate(&cfg)
        .unwrap_err();
    assert!(
        matches!(
            e,
            EvalError::NonFinite {
                field: "detection_score",
                ..
            }
        ) && e.to_string().contains("\"a\""),
        "{e}"
    );
    let unknown = ONE.replace("\"car\"", "\"tram\"");
    let e = Submission::from_json_str(&unknown, "u")
        .unwrap()
        .validate(&cfg)
        .unwrap_err();
    assert!(matches!(e, EvalError::UnknownClass { .. }) && e.to_string().contains("tram"));
    let attr = ONE.replace("vehicle.moving", "vehicle.flying");
    let e = Submission::from_json_str(&attr, "a")
        .unwrap()
        .validate(&cfg)
        .unwrap_err();
    assert!(matches!(e, EvalError::UnknownAttribute { .. }));
    // Any known attribute is accepted for any class, as the devkit does.
    let other = ONE.replace("vehicle.moving", "pedestrian.moving");
    Submission::from_json_str(&other, "o")
        .unwrap()
        .validate(&cfg)
        .unwrap();
    let zero = ONE.replace("[2, 4, 1.5]", "[2, 0, 1.5]");
    let e = Submission::from_json_str(&zero, "z")
        .unwrap()
        .validate(&cfg)
        .unwrap_err();
    assert!(matches!(e, EvalError::NonPositiveSize { .. }));
    let no_score = ONE.replace("\"detection_score\": 0.5,", "");
    let s = Submission::from_json_str(&no_score, "ns").unwrap();
    assert_eq!(s.results.get("a")[0].detection_score, -1.0);
}

#[test]
fn too_many_boxes() {
    let cfg = DetectionConfig::truckscenes_cvpr_2024();
    let mut s = Submission::new(Meta::radar_only());
    let b = EvalBox::new("a", [0.0; 3], [1.0; 3], [1.0, 0.0, 0.0, 0.0], "car");
    s.results.add_boxes("a", vec![b.clone(); 500]);
    s.validate(&cfg).unwrap();
    s.results.add_boxes("a", [b]);
    let e = s.validate(&cfg).unwrap_err();
    assert!(
        matches!(
            e,
            EvalError::TooManyBoxes {
                count: 501,
                max: 500,
                ..
            }
        ),
        "{e}"
    );
}

/// A submission of `n` samples x 60 boxes (over 1 MiB as JSON), names varied.
fn big(n: usize) -> Submission {
    let mut s = Submission::new(Meta::radar_only());
    for k in 0..n {
        let t = format!("{k:032x}");
        let boxes: Vec<EvalBox> = (0..60)
            .map(|j| {
                // Binary fractions: short decimals that every parser reads back exactly.
                let x = (k * 64 + j) as f64 / 16.0;
                let mut b = EvalBox::new(
                    &t,
                    [x, -x, 0.5],
                    [1.0, 2.0, 1.5],
                    [1.0, 0.0, 0.0, 0.0],
                    "car",
                );
                b.detection_score = (j % 32) as f64 / 32.0;
                b.velocity = if j % 7 == 0 {
                    [f64::NAN, 0.25]
                } else {
                    [x, 0.0]
                };
                b.attribute_name = if j % 3 == 0 {
                    "".into()
                } else {
                    "vehicle.moving".into()
                };
                b
            })
            .collect();
        s.results
            .add_boxes(&t, if k % 9 == 4 { Vec::new() } else { boxes });
    }
    s
}

fn same(a: &Submission, b: &Submission) {
    assert_eq!(a.meta, b.meta);
    assert_eq!(
        a.results.sample_tokens().collect::<Vec<_>>(),
        b.results.sample_tokens().collect::<Vec<_>>()
    );
    for ((_, x), (_, y)) in a.results.iter().zip(b.results.iter()) {
        assert_eq!(x.len(), y.len());
        for (p, q) in x.iter().zip(y) {
            // NaN-aware equality of every field.
            assert_eq!(format!("{p:?}"), format!("{q:?}"));
        }
    }
}

fn whole(text: &str) -> Submission {
    let parsed = parse_whole(text, "t").unwrap();
    let mut results = EvalBoxes::new();
    for sample in parsed.results {
        let (token, boxes) = sample.unwrap();
        results.add_boxes(&token, boxes);
    }
    Submission {
        meta: parsed.meta,
        results,
    }
}

#[test]
fn parallel_parse_equals_the_whole_parse() {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    pool.install(|| {
        let sub = big(150);
        // Our writer (NaN literals, a line per sample) and Python's compact separators.
        let ours = sub.to_json_string();
        assert!(ours.len() > PARALLEL_MIN_BYTES);
        let compact = ours.replace(",\n\"", ",\"").replace(", ", ",").replace(": ", ":");
        for text in [&ours, &compact] {
            let nan_free = text.replace("NaN", "0.5");
            assert!(parse_in_parallel(&nan_free).is_some(), "fast path taken");
            let fast = Submission::from_json_str(&nan_free, "t").unwrap();
            same(&fast, &whole(&nan_free));
            // With NaN: the literal mapping, then the fast path on the mapped text.
            let fast = Submission::from_json_str(text, "t").unwrap();
            same(&fast, &sub);
        }
        // Cut candidates inside strings (`"x}],"`) and inside boxes (an extra field holding
        // objects), and `results` not last: the cut runs fail to parse and the whole parse
        // takes over, with the same result.
        let tricky = ours.replace(
            "\"vehicle.moving\"}",
            "\"vehicle.moving\", \"note\": \"x}],\", \"q\": \"}], \\\"y\\\": [\", \"extra\": [{\"a\": 1}], \"more\": [1]}",
        );
        let fast = Submission::from_json_str(&tricky, "t").unwrap();
        same(&fast, &whole(&tricky));
        same(&fast, &sub);
        let results_first = format!(
            "{{\"results\": {}, \"meta\": {{\"use_radar\": true}}}}",
            &compact[compact.find("\"results\":").unwrap() + 10..compact.len() - 2]
        );
        assert!(parse_in_parallel(&results_first).is_none());
        same(&Submission::from_json_str(&results_first, "t").unwrap(), &sub);
        // A sample repeated in two runs: the error of the whole parse.
        let a = big(150).to_json_string();
        let dup = a.replacen(&format!("{:032x}", 149), &format!("{:032x}", 0), 62);
        let e = Submission::from_json_str(&dup, "d").unwrap_err();
        assert!(matches!(e, EvalError::Json { .. }) && e.to_string().contains("duplicate key"), "{e}");
        // Separators that are not JSON whitespace (a form feed) are rejected as the whole
        // parse rejects them; a trailing comma too.
        let ff = ours.replace(",\n\"", ",\u{c}\n\"");
        assert!(matches!(Submission::from_json_str(&ff, "f"), Err(EvalError::Json { .. })));
        let trailing = format!("{}, }}}}", ours.trim_end().strip_suffix("}}").unwrap());
        assert!(matches!(Submission::from_json_str(&trailing, "t"), Err(EvalError::Json { .. })));
        // Box errors found in several runs: the first in file order is reported.
        let bad_len = |t: &str, k: usize| {
            let key = format!("\"{k:032x}\": [{{\"sample_token\": \"{k:032x}\", \"translation\": [");
            let at = t.find(&key).unwrap() + key.len();
            format!("{}0.0, {}", &t[..at], &t[at..])
        };
        let two = bad_len(&bad_len(&ours, 140), 20);
        match Submission::from_json_str(&two, "l") {
            Err(EvalError::BadLength { sample_token, .. }) => {
                assert_eq!(sample_token, format!("{:032x}", 20))
            }
            other => panic!("{other:?}"),
        }
        // A malformed box deep in the file: the whole parse's line and column.
        let needle = "\"size\": [1.0, 2.0, 1.5]";
        let (at, _) = ours.match_indices(needle).nth(5000).unwrap();
        let bad = format!("{}\"size\": [1.0, 2.0,, 1.5]{}", &ours[..at], &ours[at + needle.len()..]);
        let e = Submission::from_json_str(&bad, "b").unwrap_err();
        assert!(matches!(e, EvalError::Json { line, .. } if line > 80), "{e}");
    });
}

/// The hand-written run reader gives the serde reader's result wherever it answers, and
/// declines (so that serde answers) on everything it does not handle.
#[test]
fn fast_reader_equals_serde_reader() {
    let bx = |extra: &str| {
        format!(
            "{{\"sample_token\": \"a\", \"translation\": [1, -2.5e3, 3.25], \"size\": [2, 4, 1.5], \
             \"rotation\": [1, 0, 0, -0.0], \"velocity\": [0.1, 0.5], \"detection_name\": \"car\", \
             \"detection_score\": 0.5, \"attribute_name\": \"vehicle.moving\"{extra}}}"
        )
    };
    let debug = |r: Option<Vec<(String, Converted)>>| format!("{r:?}");
    let runs = [
        format!("\"a\": [{}]", bx("")),
        format!(
            "\"a\": [{}, {}], \"b\": []",
            bx(""),
            bx(", \"num_pts\": 7.9")
        ),
        format!("\"a\":[{}],\"b\":[ ]", bx(", \"visibility\": 1")),
        format!(
            "\"a\": [{}]",
            bx(", \"visibility\": 1.0, \"num_pts\": null")
        ),
        format!("\"a\": [{}]", bx(", \"visibility\": true")),
        format!("\"a\": [{}]", bx(", \"visibility\": 2")),
        format!("\"a\": [{}]", bx(", \"visibility\": null")),
        format!("\"a\": [{}]", bx(", \"visibility\": \"1\"")),
        format!(
            "\"a\": [{}]",
            bx(", \"extra\": {\"x\": [1, {\"y\": null}, true, \"s\"], \"z\": -1e-7}")
        ),
        format!("\"a\": [{}]", bx(", \"extra\": 1e999")),
        format!("\"a\": [{}]", bx(", \"translation\": [1, 2, 3]")),
        format!(
            "\"a\": [{}]",
            bx("").replace("\"detection_score\": 0.5, ", "")
        ),
        format!(
            "\"a\": [{}]",
            bx("").replace("\"attribute_name\": \"vehicle.moving\"", "\"num_pts\": -3")
        ),
        format!(
            "\"a\": [{}]",
            bx("").replace("\"detection_name\": \"car\", ", "")
        ),
        format!("\"a\": [{}]", bx("").replace("0.5, \"attr", "null, \"attr")),
        format!(
            "\"a\": [{}]",
            bx("").replace("[0.1, 0.5]", "[null, 0.5, 7]")
        ),
        format!("\"a\": [{}]", bx("").replace("[0.1, 0.5]", "[]")),
        format!("\"a\": [{}]", bx("").replace("[0.1, 0.5]", "[0.1,]")),
        format!(
            "\"a\": [{}]",
            bx("").replace("[0.1, 0.5]", "[0.1, \"0.5\"]")
        ),
        format!("\"a\": [{}]", bx("").replace("[0.1, 0.5]", "[01, 0.5]")),
        format!("\"a\": [{}]", bx("").replace("[0.1, 0.5]", "[1e400, 0.5]")),
        format!("\"a\": [{}]", bx("").replace("\"car\"", "\"c\\u0061r\"")),
        format!(
            "\"a\": [{}]",
            bx("").replace("\"sample_token\": \"a\"", "\"sample_t\\u006fken\": \"a\"")
        ),
        format!("\"\\u0061\": [{}]", bx("")),
        format!(
            "\"a\": [{}]",
            bx("").replace("\"sample_token\": \"a\"", "\"sample_token\": \"b\"")
        ),
        format!(
            "\"a\": [{}, {}]",
            bx("").replace("[2, 4, 1.5]", "[2, 4]"),
            bx("").replace("[1, 0, 0, -0.0]", "[1]")
        ),
        format!(
            "\"a\": [{}, {}]",
            bx("").replace("[2, 4, 1.5]", "[2, 4]"),
            bx("").replace("[1, 0, 0, -0.0]", "[1,,]")
        ),
        format!("\"a\": [{}]", bx("").replace("\"car\"", "\"ca\u{1}r\"")),
        format!(
            "\"a\": [{}]",
            bx("").replace("\"car\"", "\"c\u{e4}r \u{1F69A}\"")
        ),
        format!("\"a\": [{}],", bx("")),
        format!("\"a\": [{}] x", bx("")),
        format!("\"a\": [{},]", bx("")),
        format!("\"a\": [{}]", bx("").replace("}", ",}")),
        format!(
            "\"a\" : [ {} ] , \"b\" :\n\t[]\r\n",
            bx("").replace(", ", " ,\n ")
        ),
        String::new(),
        "  ".into(),
    ];
    let mut answered = 0;
    for run in &runs {
        let serde = parse_members_serde(run);
        if let Some(fast) = super::fast::parse_members(run) {
            answered += 1;
            assert_eq!(debug(Some(fast)), debug(serde), "{run}");
        }
    }
    assert!(answered >= 15, "{answered}");
    // Python's NaN where a value goes: as the serde path reads it after the literal
    // mapping; `Infinity` is left to that path, which rejects it.
    for (nan, null) in [
        ("[NaN, 0.5]", "[null, 0.5]"),
        ("\"detection_score\": 0.5", "\"detection_score\": NaN"),
    ] {
        let run = format!(
            "\"a\": [{}]",
            bx(", \"num_pts\": NaN, \"visibility\": NaN").replace(nan, null)
        );
        let text = format!("{{\"meta\": {{}}, \"results\": {{{run}}}}}");
        let mapped = python_literals_to_json(&text).into_owned();
        let fast = super::fast::parse_members(&run).expect("answered");
        let serde = parse_members_serde(&mapped[mapped.find("\"a\"").unwrap()..mapped.len() - 2]);
        assert_eq!(debug(Some(fast)), debug(serde));
        same(
            &Submission::from_json_str(&text, "t").unwrap(),
            &whole(&text),
        );
    }
    let inf = format!(
        "\"a\": [{}]",
        bx("").replace("[0.1, 0.5]", "[Infinity, 0.5]")
    );
    assert!(super::fast::parse_members(&inf).is_none());
    // Whole files: the same submission or the same error as the serde reader alone.
    for run in &runs {
        let text = format!("{{\"meta\": {{\"use_radar\": true}}, \"results\": {{{run}}}}}");
        let ours = Submission::from_json_str(&text, "t");
        let serde = parse_whole(&text, "t").and_then(|parsed| {
            let mut results = EvalBoxes::new();
            for c in parsed.results {
                let (token, boxes) = c?;
                results.add_boxes_vec(token, boxes);
            }
            Ok(Submission {
                meta: parsed.meta,
                results,
            })
        });
        match (ours, serde) {
            (Ok(a), Ok(b)) => same(&a, &b),
            (Err(a), Err(b)) => assert_eq!(a.to_string(), b.to_string(), "{run}"),
            (a, b) => panic!("{run}: {a:?} vs {b:?}"),
        }
    }
}

/// Found by the `submission` fuzz target: a form feed (or another character that Rust's
/// `trim_end` / `is_ascii_whitespace` take for whitespace but JSON does not) before the closing
/// braces, or around `"results":`, made the fast path accept a file that serde, and the
/// devkit's `json.load`, refuse. Each is now the serde error; with JSON whitespace in the same
/// places the file reads.
#[test]
fn non_json_whitespace_around_results_is_refused_like_serde() {
    let meta = "{\"meta\": {\"use_radar\": true}, ";
    let body = "{\"a\": []}";
    for ws in ["\u{c}", "\u{b}", "\u{a0}", "\u{2028}", "\r\r\u{c}\r"] {
        for text in [
            format!("{meta}\"results\": {body}{ws}}}"),
            format!("{meta}\"results\": {body}}}{ws}"),
            format!("{meta}\"results\"{ws}: {body}}}"),
            format!("{meta}\"results\":{ws}{body}}}"),
        ] {
            let (ours, serde) = fuzzing::whole(&text);
            assert_eq!(ours, serde, "{text:?}");
            assert!(
                matches!(
                    Submission::from_json_str(&text, "t"),
                    Err(EvalError::Json { .. })
                ),
                "{text:?}"
            );
            let json_ws = text.replace(ws, " \t\r\n");
            let s = Submission::from_json_str(&json_ws, "t").unwrap();
            assert!(s.results.contains("a"), "{json_ws:?}");
            let (ours, serde) = fuzzing::whole(&json_ws);
            assert_eq!(ours, serde);
        }
    }
}

/// The fuzz target's oracle itself: on NaN runs (mapped for serde as a whole-file parse maps
/// them) and on samples whose token index is a hash map, equal readings compare equal.
#[test]
fn the_fuzz_oracle_compares_readings_not_hash_map_order() {
    let bx = "{\"sample_token\": \"t\", \"translation\": [1, 2, 3], \"size\": [1, 1, 1], \
              \"rotation\": [1, 0, 0, 0], \"velocity\": [NaN, 0.5], \"detection_name\": \"car\"}";
    let run = format!("\"t\": [{bx}], \"u\": [], \"v\": []");
    let (fast, serde) = fuzzing::members(&run);
    assert_eq!(fast.expect("the fast reader answers"), serde);
    let text = format!("{{\"meta\": {{\"use_radar\": true}}, \"results\": {{{run}}}}}");
    let (ours, serde) = fuzzing::whole(&text);
    assert_eq!(ours, serde);
    assert!(ours.contains("\"v\": []"), "{ours}");
}
