//! A hand-written reader for the runs of submission members (`"<token>": [<box>, ...], ...`)
//! that gives exactly what the serde reader ([`super::serde_reader`]) gives, about three times
//! faster: the known box schema is read straight into [`EvalBox`]es, and numbers are converted
//! by a port of serde_json 1.0's own number parser (its default, without `float_roundtrip`:
//! integer significand and a power-of-ten exponent, then one multiplication or division), so
//! every `f64` is bit for bit serde_json's, including its rounding and its "number out of
//! range" errors.
//!
//! The contract is one-sided: [`parse_members`] returns `Some` only for text that the serde
//! reader reads, with the same result, and `None` for anything it does not handle or that is
//! not valid; the caller then runs the serde reader, so errors, and everything rare, are
//! exactly the serde reader's. Handled: the fields of `RawBox` in any order, unknown fields
//! with any value (skipped as serde ignores them), `null` numbers, and Python's `NaN` where a
//! value goes (the caller's serde path reads `NaN` as `null`; see
//! `serde_reader::python_literals_to_json`). Not handled (so `None`): strings with escapes or
//! control characters, duplicate fields, missing required fields, `Infinity`, values of the
//! wrong type, nesting deeper than 64.

use super::super::boxes::EvalBox;
use super::super::error::EvalError;
use super::serde_reader::Converted;
use std::sync::Arc;

/// serde_json's `POW10` table, `1e0` ..= `1e308` (Rust literals, correctly rounded, as there).
#[rustfmt::skip]
static POW10: [f64; 309] = [
    1e000, 1e001, 1e002, 1e003, 1e004, 1e005, 1e006, 1e007, 1e008, 1e009,
    1e010, 1e011, 1e012, 1e013, 1e014, 1e015, 1e016, 1e017, 1e018, 1e019,
    1e020, 1e021, 1e022, 1e023, 1e024, 1e025, 1e026, 1e027, 1e028, 1e029,
    1e030, 1e031, 1e032, 1e033, 1e034, 1e035, 1e036, 1e037, 1e038, 1e039,
    1e040, 1e041, 1e042, 1e043, 1e044, 1e045, 1e046, 1e047, 1e048, 1e049,
    1e050, 1e051, 1e052, 1e053, 1e054, 1e055, 1e056, 1e057, 1e058, 1e059,
    1e060, 1e061, 1e062, 1e063, 1e064, 1e065, 1e066, 1e067, 1e068, 1e069,
    1e070, 1e071, 1e072, 1e073, 1e074, 1e075, 1e076, 1e077, 1e078, 1e079,
    1e080, 1e081, 1e082, 1e083, 1e084, 1e085, 1e086, 1e087, 1e088, 1e089,
    1e090, 1e091, 1e092, 1e093, 1e094, 1e095, 1e096, 1e097, 1e098, 1e099,
    1e100, 1e101, 1e102, 1e103, 1e104, 1e105, 1e106, 1e107, 1e108, 1e109,
    1e110, 1e111, 1e112, 1e113, 1e114, 1e115, 1e116, 1e117, 1e118, 1e119,
    1e120, 1e121, 1e122, 1e123, 1e124, 1e125, 1e126, 1e127, 1e128, 1e129,
    1e130, 1e131, 1e132, 1e133, 1e134, 1e135, 1e136, 1e137, 1e138, 1e139,
    1e140, 1e141, 1e142, 1e143, 1e144, 1e145, 1e146, 1e147, 1e148, 1e149,
    1e150, 1e151, 1e152, 1e153, 1e154, 1e155, 1e156, 1e157, 1e158, 1e159,
    1e160, 1e161, 1e162, 1e163, 1e164, 1e165, 1e166, 1e167, 1e168, 1e169,
    1e170, 1e171, 1e172, 1e173, 1e174, 1e175, 1e176, 1e177, 1e178, 1e179,
    1e180, 1e181, 1e182, 1e183, 1e184, 1e185, 1e186, 1e187, 1e188, 1e189,
    1e190, 1e191, 1e192, 1e193, 1e194, 1e195, 1e196, 1e197, 1e198, 1e199,
    1e200, 1e201, 1e202, 1e203, 1e204, 1e205, 1e206, 1e207, 1e208, 1e209,
    1e210, 1e211, 1e212, 1e213, 1e214, 1e215, 1e216, 1e217, 1e218, 1e219,
    1e220, 1e221, 1e222, 1e223, 1e224, 1e225, 1e226, 1e227, 1e228, 1e229,
    1e230, 1e231, 1e232, 1e233, 1e234, 1e235, 1e236, 1e237, 1e238, 1e239,
    1e240, 1e241, 1e242, 1e243, 1e244, 1e245, 1e246, 1e247, 1e248, 1e249,
    1e250, 1e251, 1e252, 1e253, 1e254, 1e255, 1e256, 1e257, 1e258, 1e259,
    1e260, 1e261, 1e262, 1e263, 1e264, 1e265, 1e266, 1e267, 1e268, 1e269,
    1e270, 1e271, 1e272, 1e273, 1e274, 1e275, 1e276, 1e277, 1e278, 1e279,
    1e280, 1e281, 1e282, 1e283, 1e284, 1e285, 1e286, 1e287, 1e288, 1e289,
    1e290, 1e291, 1e292, 1e293, 1e294, 1e295, 1e296, 1e297, 1e298, 1e299,
    1e300, 1e301, 1e302, 1e303, 1e304, 1e305, 1e306, 1e307, 1e308,
];

/// Nesting allowed inside an ignored field's value (serde_json's own limit is 128).
const MAX_DEPTH: usize = 64;

/// serde_json's `overflow!(a * 10 + b, u64::MAX)`.
fn overflows(a: u64, b: u64) -> bool {
    a >= u64::MAX / 10 && (a > u64::MAX / 10 || b > u64::MAX % 10)
}

/// Below this a significand takes 8 more digits without overflowing a `u64`, so that
/// [`eight_digits`] may stand for eight turns of serde_json's digit loop (each of which would
/// pass its overflow check).
const EIGHT_DIGITS_BELOW: u64 = 100_000_000_000;

/// The value of the next 8 bytes if all are ASCII digits (fast_float's SWAR conversion).
fn eight_digits(b: &[u8]) -> Option<u64> {
    let v = u64::from_le_bytes(b.get(..8)?.try_into().ok()?);
    let high = 0xF0F0_F0F0_F0F0_F0F0;
    if (v & high) | (((v.wrapping_add(0x0606_0606_0606_0606)) & high) >> 4) != 0x3333_3333_3333_3333
    {
        return None;
    }
    let mut v = v - 0x3030_3030_3030_3030;
    v = v * 10 + (v >> 8);
    let mask = 0x0000_00FF_0000_00FF;
    let mul1 = 100 + (1_000_000 << 32);
    let mul2 = 1 + (10_000 << 32);
    Some(((v & mask).wrapping_mul(mul1)).wrapping_add(((v >> 16) & mask).wrapping_mul(mul2)) >> 32)
}

/// Byte-string equality by 8-byte words (the keys and tokens compared here are short, and a
/// `memcmp` call per key costs more than the comparison).
fn same_bytes(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let word = |s: &[u8], i: usize| u64::from_le_bytes(s[i..i + 8].try_into().unwrap());
    let n = a.len();
    if n < 8 {
        return a == b;
    }
    let mut i = 0;
    while i + 8 <= n {
        if word(a, i) != word(b, i) {
            return false;
        }
        i += 8;
    }
    // The last, overlapping word covers the tail.
    word(a, n - 8) == word(b, n - 8)
}

/// A position in the text of a run.
struct Cursor<'a> {
    s: &'a str,
    b: &'a [u8],
    i: usize,
    /// Class and attribute names seen so far, shared by every box that carries them.
    names: Vec<Arc<str>>,
}

impl<'a> Cursor<'a> {
    fn new(s: &'a str) -> Self {
        Self {
            s,
            b: s.as_bytes(),
            i: 0,
            names: Vec::new(),
        }
    }

    /// `name` as a shared string (the runs hold a dozen distinct names).
    fn intern(&mut self, name: &str) -> Arc<str> {
        match self
            .names
            .iter()
            .find(|n| same_bytes(n.as_bytes(), name.as_bytes()))
        {
            Some(n) => n.clone(),
            None => {
                let n: Arc<str> = name.into();
                self.names.push(n.clone());
                n
            }
        }
    }

    fn peek(&self) -> Option<u8> {
        self.b.get(self.i).copied()
    }

    /// serde_json's `peek_or_null`: the next byte, or 0 at the end.
    fn peek0(&self) -> u8 {
        self.b.get(self.i).copied().unwrap_or(0)
    }

    /// Skips JSON whitespace (serde_json's set: space, `\n`, `\t`, `\r`).
    fn ws(&mut self) {
        while let Some(b' ' | b'\n' | b'\t' | b'\r') = self.peek() {
            self.i += 1;
        }
    }

    fn eat(&mut self, c: u8) -> Option<()> {
        (self.peek() == Some(c)).then(|| self.i += 1)
    }

    fn literal(&mut self, word: &[u8]) -> Option<()> {
        self.b[self.i..]
            .starts_with(word)
            .then(|| self.i += word.len())
    }

    /// A string without escapes or control characters, at its opening quote.
    fn string(&mut self) -> Option<&'a str> {
        self.eat(b'"')?;
        let start = self.i;
        let len = self.b[start..]
            .iter()
            .position(|&c| c == b'"' || c == b'\\' || c < 0x20)?;
        if self.b[start + len] != b'"' {
            return None;
        }
        self.i = start + len + 1;
        Some(&self.s[start..start + len])
    }

    /// A number as serde_json's `deserialize_f64` converts it (`u64` and `i64` values cast),
    /// at its first byte; `None` where serde_json fails.
    fn number(&mut self) -> Option<f64> {
        let positive = if self.peek() == Some(b'-') {
            self.i += 1;
            false
        } else {
            true
        };
        self.parse_integer(positive)
    }

    fn parse_integer(&mut self, positive: bool) -> Option<f64> {
        let next = self.peek()?;
        self.i += 1;
        match next {
            b'0' => {
                if self.peek0().is_ascii_digit() {
                    return None;
                }
                self.parse_number(positive, 0)
            }
            c @ b'1'..=b'9' => {
                let mut significand = (c - b'0') as u64;
                loop {
                    if significand < EIGHT_DIGITS_BELOW
                        && let Some(v) = eight_digits(&self.b[self.i..])
                    {
                        significand = significand * 100_000_000 + v;
                        self.i += 8;
                        continue;
                    }
                    match self.peek0() {
                        c @ b'0'..=b'9' => {
                            let digit = (c - b'0') as u64;
                            if overflows(significand, digit) {
                                return self.parse_long_integer(positive, significand);
                            }
                            self.i += 1;
                            significand = significand * 10 + digit;
                        }
                        _ => return self.parse_number(positive, significand),
                    }
                }
            }
            _ => None,
        }
    }

    fn parse_number(&mut self, positive: bool, significand: u64) -> Option<f64> {
        match self.peek0() {
            b'.' => self.parse_decimal(positive, significand, 0),
            b'e' | b'E' => self.parse_exponent(positive, significand, 0),
            _ if positive => Some(significand as f64),
            _ => {
                let neg = (significand as i64).wrapping_neg();
                // serde_json: a float on `-0` or below i64::MIN, else an i64.
                Some(if neg >= 0 {
                    -(significand as f64)
                } else {
                    neg as f64
                })
            }
        }
    }

    fn parse_decimal(
        &mut self,
        positive: bool,
        mut significand: u64,
        exponent_before_decimal_point: i32,
    ) -> Option<f64> {
        self.i += 1;
        let mut exponent_after_decimal_point = 0;
        while significand < EIGHT_DIGITS_BELOW
            && let Some(v) = eight_digits(&self.b[self.i..])
        {
            significand = significand * 100_000_000 + v;
            self.i += 8;
            exponent_after_decimal_point -= 8;
        }
        while let c @ b'0'..=b'9' = self.peek0() {
            let digit = (c - b'0') as u64;
            if overflows(significand, digit) {
                let exponent = exponent_before_decimal_point + exponent_after_decimal_point;
                return self.parse_decimal_overflow(positive, significand, exponent);
            }
            self.i += 1;
            significand = significand * 10 + digit;
            exponent_after_decimal_point -= 1;
        }
        if exponent_after_decimal_point == 0 {
            return None;
        }
        let exponent = exponent_before_decimal_point + exponent_after_decimal_point;
        match self.peek0() {
            b'e' | b'E' => self.parse_exponent(positive, significand, exponent),
            _ => f64_from_parts(positive, significand, exponent),
        }
    }

    fn parse_exponent(
        &mut self,
        positive: bool,
        significand: u64,
        starting_exp: i32,
    ) -> Option<f64> {
        self.i += 1;
        let positive_exp = match self.peek0() {
            b'+' => {
                self.i += 1;
                true
            }
            b'-' => {
                self.i += 1;
                false
            }
            _ => true,
        };
        let next = self.peek()?;
        self.i += 1;
        let mut exp = match next {
            c @ b'0'..=b'9' => (c - b'0') as i32,
            _ => return None,
        };
        while let c @ b'0'..=b'9' = self.peek0() {
            self.i += 1;
            let digit = (c - b'0') as i32;
            if exp >= i32::MAX / 10 && (exp > i32::MAX / 10 || digit > i32::MAX % 10) {
                return self.parse_exponent_overflow(positive, significand == 0, positive_exp);
            }
            exp = exp * 10 + digit;
        }
        let final_exp = if positive_exp {
            starting_exp.saturating_add(exp)
        } else {
            starting_exp.saturating_sub(exp)
        };
        f64_from_parts(positive, significand, final_exp)
    }

    /// Integer digits past what a `u64` holds only scale the significand.
    fn parse_long_integer(&mut self, positive: bool, significand: u64) -> Option<f64> {
        let mut exponent = 0;
        loop {
            match self.peek0() {
                b'0'..=b'9' => {
                    self.i += 1;
                    exponent += 1;
                }
                b'.' => return self.parse_decimal(positive, significand, exponent),
                b'e' | b'E' => return self.parse_exponent(positive, significand, exponent),
                _ => return f64_from_parts(positive, significand, exponent),
            }
        }
    }

    /// Fraction digits past what a `u64` holds are ignored.
    fn parse_decimal_overflow(
        &mut self,
        positive: bool,
        significand: u64,
        exponent: i32,
    ) -> Option<f64> {
        while self.peek0().is_ascii_digit() {
            self.i += 1;
        }
        match self.peek0() {
            b'e' | b'E' => self.parse_exponent(positive, significand, exponent),
            _ => f64_from_parts(positive, significand, exponent),
        }
    }

    fn parse_exponent_overflow(
        &mut self,
        positive: bool,
        zero_significand: bool,
        positive_exp: bool,
    ) -> Option<f64> {
        if !zero_significand && positive_exp {
            return None;
        }
        while self.peek0().is_ascii_digit() {
            self.i += 1;
        }
        Some(if positive { 0.0 } else { -0.0 })
    }

    /// `Option<f64>` as the serde reader reads it, `null` (and `NaN`) as NaN; at the value.
    fn num(&mut self) -> Option<Option<f64>> {
        match self.peek()? {
            b'n' => self.literal(b"null").map(|()| None),
            b'N' => self.literal(b"NaN").map(|()| None),
            b'-' | b'0'..=b'9' => self.number().map(Some),
            _ => None,
        }
    }

    /// `NumArray<N>`: the first `N` numbers (NaN for `null`) and the length; at the `[`.
    fn num_array<const N: usize>(&mut self) -> Option<([f64; N], usize)> {
        self.eat(b'[')?;
        let mut values = [f64::NAN; N];
        let mut len = 0;
        self.ws();
        if self.eat(b']').is_some() {
            return Some((values, 0));
        }
        loop {
            self.ws();
            let v = self.num()?;
            if len < N {
                values[len] = v.unwrap_or(f64::NAN);
            }
            len += 1;
            self.ws();
            match self.peek()? {
                b',' => self.i += 1,
                b']' => {
                    self.i += 1;
                    return Some((values, len));
                }
                _ => return None,
            }
        }
    }

    /// Skips any value as serde's `IgnoredAny` would accept it; at the value.
    fn skip_value(&mut self, depth: usize) -> Option<()> {
        if depth > MAX_DEPTH {
            return None;
        }
        match self.peek()? {
            b'"' => self.string().map(|_| ()),
            b'n' => self.literal(b"null"),
            b'N' => self.literal(b"NaN"),
            b't' => self.literal(b"true"),
            b'f' => self.literal(b"false"),
            b'-' | b'0'..=b'9' => self.number().map(|_| ()),
            open @ (b'[' | b'{') => {
                let close = if open == b'[' { b']' } else { b'}' };
                self.i += 1;
                self.ws();
                if self.eat(close).is_some() {
                    return Some(());
                }
                loop {
                    self.ws();
                    if open == b'{' {
                        self.string()?;
                        self.ws();
                        self.eat(b':')?;
                        self.ws();
                    }
                    self.skip_value(depth + 1)?;
                    self.ws();
                    match self.peek()? {
                        b',' => self.i += 1,
                        c if c == close => {
                            self.i += 1;
                            return Some(());
                        }
                        _ => return None,
                    }
                }
            }
            _ => None,
        }
    }

    /// OmniHD's `visibility` flag as `submission::visibility_flag` reads it; at the value.
    fn visibility(&mut self) -> Option<i64> {
        let one = match self.peek()? {
            b't' => self.literal(b"true").map(|()| true)?,
            b'f' => self.literal(b"false").map(|()| false)?,
            b'n' => self.literal(b"null").map(|()| false)?,
            b'N' => self.literal(b"NaN").map(|()| false)?,
            b'-' | b'0'..=b'9' => self.number()? == 1.0,
            _ => return None,
        };
        Some(if one { 1 } else { 0 })
    }

    /// One box object; its conversion error (token, array lengths) comes back as `Err`, in the
    /// order `submission::convert_sample` checks.
    fn read_box(&mut self, token: &Arc<str>, index: usize) -> Option<Result<EvalBox, EvalError>> {
        self.eat(b'{')?;
        let mut sample_token = None;
        let mut translation = None;
        let mut size = None;
        let mut rotation = None;
        let mut velocity = None;
        let mut detection_name = None;
        let mut detection_score = None;
        let mut attribute_name = None;
        let mut num_pts = None;
        let mut visibility = None;
        fn set<T>(slot: &mut Option<T>, v: Option<T>) -> Option<()> {
            // A repeated field is serde's "duplicate field" error.
            if slot.is_some() {
                return None;
            }
            *slot = Some(v?);
            Some(())
        }
        self.ws();
        if self.peek()? != b'}' {
            loop {
                self.ws();
                let key = self.string()?;
                self.ws();
                self.eat(b':')?;
                self.ws();
                let k = key.as_bytes();
                match (k.len(), k.first()) {
                    (12, Some(b's')) if same_bytes(k, b"sample_token") => {
                        set(&mut sample_token, self.string())?
                    }
                    (11, Some(b't')) if same_bytes(k, b"translation") => {
                        set(&mut translation, self.num_array::<3>())?
                    }
                    (4, Some(b's')) if k == b"size" => set(&mut size, self.num_array::<3>())?,
                    (8, Some(b'r')) if same_bytes(k, b"rotation") => {
                        set(&mut rotation, self.num_array::<4>())?
                    }
                    (8, Some(b'v')) if same_bytes(k, b"velocity") => {
                        set(&mut velocity, self.num_array::<2>())?
                    }
                    (14, Some(b'd')) if same_bytes(k, b"detection_name") => {
                        set(&mut detection_name, self.string())?
                    }
                    (15, Some(b'd')) if same_bytes(k, b"detection_score") => {
                        set(&mut detection_score, self.num())?
                    }
                    (14, Some(b'a')) if same_bytes(k, b"attribute_name") => {
                        set(&mut attribute_name, self.string())?
                    }
                    (7, Some(b'n')) if k == b"num_pts" => set(&mut num_pts, self.num())?,
                    (10, Some(b'v')) if same_bytes(k, b"visibility") => {
                        set(&mut visibility, self.visibility())?
                    }
                    _ => self.skip_value(0)?,
                }
                self.ws();
                match self.peek()? {
                    b',' => self.i += 1,
                    b'}' => break,
                    _ => return None,
                }
            }
        }
        self.i += 1;
        let (sample_token, detection_name) = (sample_token?, detection_name?);
        let (translation, size, rotation, velocity) = (translation?, size?, rotation?, velocity?);
        let detection_name = self.intern(detection_name);
        let attribute_name = self.intern(attribute_name.unwrap_or(""));
        Some((|| {
            if !same_bytes(sample_token.as_bytes(), token.as_bytes()) {
                return Err(EvalError::TokenMismatch {
                    sample_token: token.to_string(),
                    index,
                    box_token: sample_token.into(),
                });
            }
            fn full<const N: usize>(
                (values, len): ([f64; N], usize),
                token: &str,
                index: usize,
                field: &'static str,
            ) -> Result<[f64; N], EvalError> {
                if len != N {
                    return Err(EvalError::BadLength {
                        sample_token: token.into(),
                        index,
                        field,
                        expected: N,
                        found: len,
                    });
                }
                Ok(values)
            }
            Ok(EvalBox {
                translation: full(translation, token, index, "translation")?,
                size: full(size, token, index, "size")?,
                rotation: full(rotation, token, index, "rotation")?,
                velocity: full(velocity, token, index, "velocity")?,
                ego_translation: [0.0; 3],
                // Python's int() truncates toward zero.
                num_pts: num_pts
                    .flatten()
                    .map(|n: f64| n.trunc() as i64)
                    .unwrap_or(-1),
                detection_name,
                detection_score: match detection_score {
                    None => -1.0,
                    Some(v) => v.unwrap_or(f64::NAN),
                },
                attribute_name,
                visibility,
                sample_token: token.clone(),
            })
        })())
    }

    /// One sample's box list, at its `[`: the boxes, or the first conversion error.
    fn read_sample(&mut self, token: &str) -> Option<Result<Vec<EvalBox>, EvalError>> {
        let token: Arc<str> = token.into();
        self.eat(b'[')?;
        let mut boxes = Ok(Vec::new());
        self.ws();
        if self.eat(b']').is_some() {
            return Some(boxes);
        }
        let mut index = 0;
        loop {
            self.ws();
            let b = self.read_box(&token, index)?;
            // After an error the rest is still read: a later syntax error wins, as in the
            // serde reader, which parses the whole list before converting it.
            match (&mut boxes, b) {
                (Ok(v), Ok(b)) => v.push(b),
                (Ok(_), Err(e)) => boxes = Err(e),
                (Err(_), _) => {}
            }
            index += 1;
            self.ws();
            match self.peek()? {
                b',' => self.i += 1,
                b']' => {
                    self.i += 1;
                    return Some(boxes);
                }
                _ => return None,
            }
        }
    }
}

/// serde_json's `f64_from_parts` (without `float_roundtrip`).
fn f64_from_parts(positive: bool, significand: u64, mut exponent: i32) -> Option<f64> {
    let mut f = significand as f64;
    loop {
        match POW10.get(exponent.wrapping_abs() as usize) {
            Some(&pow) => {
                if exponent >= 0 {
                    f *= pow;
                    if f.is_infinite() {
                        return None;
                    }
                } else {
                    f /= pow;
                }
                break;
            }
            None => {
                if f == 0.0 {
                    break;
                }
                if exponent >= 0 {
                    return None;
                }
                f /= 1e308;
                exponent += 308;
            }
        }
    }
    Some(if positive { f } else { -f })
}

/// A run of `results` members, `"<token>": [<box>, ...], ...` (the object's braces left out):
/// (token, converted sample) pairs in order, or `None` (see the module doc). Samples are
/// converted as they are read.
pub(super) fn parse_members(run: &str) -> Option<Vec<(String, Converted)>> {
    let mut c = Cursor::new(run);
    let mut out = Vec::new();
    c.ws();
    if c.peek().is_none() {
        return Some(out);
    }
    loop {
        let token = c.string()?;
        c.ws();
        c.eat(b':')?;
        c.ws();
        let sample = c.read_sample(token)?;
        out.push((
            token.to_string(),
            sample.map(|boxes| (token.to_string(), boxes)),
        ));
        c.ws();
        match c.peek() {
            None => return Some(out),
            Some(b',') => c.i += 1,
            Some(_) => return None,
        }
        c.ws();
        c.peek()?;
    }
}

/// The number alone, as [`Cursor::number`] reads it, requiring the whole text (tests).
#[cfg(test)]
pub(super) fn number(text: &str) -> Option<f64> {
    let mut c = Cursor::new(text);
    let v = c.number()?;
    (c.i == text.len()).then_some(v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `number` agrees with serde_json's `f64` bit for bit, and fails exactly where it fails.
    fn agrees(text: &str) {
        let serde = serde_json::from_str::<f64>(text).ok();
        let ours = number(text);
        assert_eq!(
            ours.map(f64::to_bits),
            serde.map(f64::to_bits),
            "{text:?}: ours {ours:?}, serde_json {serde:?}"
        );
    }

    #[test]
    fn numbers_are_serde_jsons_bit_for_bit() {
        for t in [
            "0",
            "-0",
            "0.0",
            "-0.0",
            "1",
            "-1",
            "12",
            "0.5",
            "-0.5",
            "1e5",
            "1E5",
            "1e+5",
            "1e-5",
            "-1.5e-300",
            "2.5e308",
            "1e308",
            "1.7976931348623157e308",
            "1e309",
            "1e400",
            "-1e400",
            "1e-400",
            "0e999999999999",
            "0e-99999999999",
            "1e-99999999999",
            "1e99999999999",
            "5e-324",
            "2e-324",
            "4.9406564584124654e-324",
            "18446744073709551615",
            "18446744073709551616",
            "-9223372036854775808",
            "-9223372036854775809",
            "-18446744073709551616",
            "1844674407370955161600.5",
            "184467440737095516160000000000.123e-5",
            "0.18446744073709551615",
            "0.184467440737095516159999",
            "123456789012345678901234567890",
            "0.000000000000000000000000000001234567890123456789",
            "690016.2582166478",
            "5334996.879846889",
            "0.09738589391158636",
            "-0.12434863131511031",
            "01",
            "00",
            "-",
            "-a",
            "1.",
            "1.e5",
            ".5",
            "1e",
            "1e+",
            "1e-",
            "+1",
            "1.5.5",
            "",
            "NaN",
            "Infinity",
            "0x10",
            "1_000",
            "12345678.12345678",
            "1234567812345678",
            "99999999",
            "999999999999999999999",
            "0.99999999999999999999",
            "100000000000.5",
            "99999999999.123456789",
            "1e2147483647",
            "1e2147483648",
            "1e-2147483648",
            "0.1e-2147483647",
            "10e2147483646",
        ] {
            agrees(t);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200_000 {
            let v = f64::from_bits(rng.random::<u64>());
            if !v.is_finite() {
                continue;
            }
            agrees(&format!("{v:?}"));
            agrees(&format!("{v:e}"));
            let scaled = v.abs().log10().clamp(-30.0, 30.0);
            let w = rng.random_range(-1e6..1e6) * 10f64.powf(scaled.fract());
            agrees(&format!("{w:?}"));
            agrees(&format!("{w:.25}"));
            // Random digit strings: long mantissas, leading zeros, any exponent.
            let int: String = (0..rng.random_range(1..24))
                .map(|_| char::from(b'0' + rng.random_range(0..10u8)))
                .collect();
            let frac: String = (0..rng.random_range(0..24))
                .map(|_| char::from(b'0' + rng.random_range(0..10u8)))
                .collect();
            let exp = rng.random_range(-330..330);
            let int = int.trim_start_matches('0');
            let int = if int.is_empty() { "0" } else { int };
            agrees(&format!("{int}.{frac}e{exp}"));
            agrees(&format!("-{int}.{frac}"));
            agrees(&format!("{int}{frac}"));
        }
    }

    #[test]
    fn eight_digits_matches_the_digit_loop() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..100_000 {
            let n: u64 = rng.random_range(0..100_000_000);
            let s = format!("{n:08}");
            assert_eq!(eight_digits(s.as_bytes()), Some(n));
        }
        for bad in [
            "1234567",
            "1234567a",
            "/2345678",
            ":2345678",
            "12 45678",
            "1234567\u{0}",
        ] {
            assert_eq!(eight_digits(bad.as_bytes()), None, "{bad:?}");
        }
    }

    #[test]
    fn same_bytes_is_equality() {
        let words = [
            "",
            "a",
            "size",
            "num_pts",
            "rotation",
            "velocity",
            "sample_token",
        ];
        for a in words {
            for b in words {
                assert_eq!(same_bytes(a.as_bytes(), b.as_bytes()), a == b);
            }
        }
        let t = "f615be92517fce7fe1ed7ff6b2ad26c4";
        for k in 0..t.len() {
            let mut u = t.as_bytes().to_vec();
            u[k] ^= 1;
            assert!(!same_bytes(t.as_bytes(), &u));
        }
        assert!(same_bytes(t.as_bytes(), t.to_string().as_bytes()));
    }
}
