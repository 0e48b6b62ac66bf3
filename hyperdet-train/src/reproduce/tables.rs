//! The paper's tables from the stages' stored results, as Markdown, CSV and JSON, with the
//! paper's numbers beside ours where the paper has them. Nothing is recomputed here:
//! `hyperdet tables <RUN_DIR>` calls [`render_all`] on what `reproduce` stored.

use super::exec::read_result;

/// What a table cell says while its stage has not finished.
pub const PENDING: &str = "pending";

/// A stage's result, `None` while it has not finished (no record yet); a record that cannot be
/// read is an error.
fn stage_result(work: &Path, stage: &str) -> Result<Option<Json>> {
    let dir = work.join("stages").join(stage);
    if !super::exec::record_path(&dir).exists() {
        return Ok(None);
    }
    read_result(&dir).map(Some)
}
use super::experiment::{Input, SweepTable};
use super::plan::{PlanRecord, Rows, Table1Row};
use anyhow::{Context, Result};
use hyperdet_data::atomic::write_atomic;
use serde_json::{Value as Json, json};
use std::path::Path;

/// A table cell.
#[derive(Debug, Clone)]
pub enum Cell {
    Text(String),
    /// A number and the decimals Markdown shows (CSV and JSON keep every digit; NaN is empty
    /// in CSV and null in JSON).
    Num(f64, usize),
}

impl Cell {
    fn md(&self) -> String {
        match self {
            Cell::Text(s) => s.clone(),
            Cell::Num(v, _) if !v.is_finite() => "-".into(),
            Cell::Num(v, d) => format!("{v:.d$}"),
        }
    }
    fn csv(&self) -> String {
        match self {
            Cell::Text(s) if s.contains([',', '"', '\n']) => {
                format!("\"{}\"", s.replace('"', "\"\""))
            }
            Cell::Text(s) => s.clone(),
            Cell::Num(v, _) if !v.is_finite() => String::new(),
            Cell::Num(v, _) => format!("{v}"),
        }
    }
    fn json(&self) -> Json {
        match self {
            Cell::Text(s) => Json::String(s.clone()),
            Cell::Num(v, _) if !v.is_finite() => Json::Null,
            Cell::Num(v, _) => json!(v),
        }
    }
}

fn num(v: Option<f64>, d: usize) -> Cell {
    Cell::Num(v.unwrap_or(f64::NAN), d)
}
fn text(s: impl Into<String>) -> Cell {
    Cell::Text(s.into())
}

/// One output table.
#[derive(Debug, Clone)]
pub struct Table {
    /// File stem (`table1`, `sweep-1`).
    pub name: String,
    pub title: String,
    pub columns: Vec<String>,
    pub rows: Vec<Vec<Cell>>,
    /// Whether the numbers are timings (left out of the run-to-run comparison).
    pub timing: bool,
}

impl Table {
    pub fn markdown(&self) -> String {
        let mut s = format!("### {}\n\n| {} |\n|", self.title, self.columns.join(" | "));
        for _ in &self.columns {
            s += "---|";
        }
        s += "\n";
        for r in &self.rows {
            s += &format!(
                "| {} |\n",
                r.iter().map(Cell::md).collect::<Vec<_>>().join(" | ")
            );
        }
        s
    }
    pub fn csv(&self) -> String {
        let mut s = self
            .columns
            .iter()
            .map(|c| Cell::Text(c.clone()).csv())
            .collect::<Vec<_>>()
            .join(",")
            + "\n";
        for r in &self.rows {
            s += &(r.iter().map(Cell::csv).collect::<Vec<_>>().join(",") + "\n");
        }
        s
    }
    pub fn json(&self) -> Json {
        let rows: Vec<Json> = self
            .rows
            .iter()
            .map(|r| {
                Json::Object(
                    self.columns
                        .iter()
                        .zip(r)
                        .map(|(c, v)| (c.clone(), v.json()))
                        .collect(),
                )
            })
            .collect();
        json!({ "title": self.title, "columns": self.columns, "rows": rows })
    }
    /// Every number of the table (for the finiteness checks of CI).
    pub fn numbers(&self) -> Vec<f64> {
        self.rows
            .iter()
            .flatten()
            .filter_map(|c| match c {
                Cell::Num(v, _) => Some(*v),
                Cell::Text(_) => None,
            })
            .collect()
    }
}

fn get<'a>(v: &'a Json, path: &str) -> Option<&'a Json> {
    path.split('.').try_fold(v, |v, p| match v {
        Json::Array(a) => p.parse::<usize>().ok().and_then(|i| a.get(i)),
        _ => v.get(p),
    })
}
fn f(v: &Json, path: &str) -> Option<f64> {
    get(v, path).and_then(Json::as_f64)
}

/// Paper Table 1 (mAP, score) by (score name, detector arch, input).
fn paper_table1(score: &str, arch: &str, input: Input) -> Option<(f64, f64)> {
    let col = match input {
        Input::SingleSweep => 0,
        Input::Refined => 1,
        Input::Edm => 2,
        Input::Flow => 3,
        Input::Student => return None,
    };
    let rows: [[(f64, f64); 4]; 2] = match score {
        "NDS" => [
            [
                (0.0619, 0.1663),
                (0.1144, 0.2084),
                (0.1314, 0.2217),
                (0.1285, 0.2200),
            ],
            [
                (0.0688, 0.1724),
                (0.1221, 0.2149),
                (0.1263, 0.2188),
                (0.1239, 0.2163),
            ],
        ],
        "ODS" => [
            [
                (0.1403, 0.2670),
                (0.3210, 0.3864),
                (0.3347, 0.3910),
                (0.3472, 0.3923),
            ],
            [
                (0.1452, 0.2635),
                (0.3362, 0.3873),
                (0.3544, 0.4023),
                (0.3426, 0.3894),
            ],
        ],
        _ => return None,
    };
    let r = match arch {
        "voxelnext" => 0,
        "centerpoint" => 1,
        _ => return None,
    };
    Some(rows[r][col])
}

/// A Table 1 row's finished runs: mAP and score per seed.
struct RowRuns {
    map: Vec<f64>,
    score: Vec<f64>,
    score_name: String,
    arch: String,
}

/// The runs of a row, `None` while any of its stages has not finished.
fn row_runs(work: &Path, row: &Table1Row) -> Result<Option<RowRuns>> {
    let mut runs = RowRuns {
        map: Vec::new(),
        score: Vec::new(),
        score_name: "NDS".into(),
        arch: String::new(),
    };
    for stage in &row.stages {
        let Some(r) = stage_result(work, stage)? else {
            return Ok(None);
        };
        runs.map.push(f(&r, "mean_ap").unwrap_or(f64::NAN));
        runs.score.push(f(&r, "score").unwrap_or(f64::NAN));
        if let Some(n) = get(&r, "score_name").and_then(Json::as_str) {
            runs.score_name = n.to_string();
        }
        if let Some(a) = get(&r, "arch").and_then(Json::as_str) {
            runs.arch = a.to_string();
        }
    }
    Ok(Some(runs))
}

/// The mean and the sample standard deviation (n - 1; NaN for one value).
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    if v.len() < 2 {
        return (mean, f64::NAN);
    }
    let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

/// How a row's runs compare with its reference row's, beyond the seeds' spread: higher only
/// when every seed of the row beats every seed of the reference (their ranges do not overlap).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Separation {
    /// One of the two rows has a single run: the spread is unknown.
    Unknown,
    Higher,
    Lower,
    Within,
}

pub fn separation(row: &[f64], reference: &[f64]) -> Separation {
    if row.len() < 2 || reference.len() < 2 {
        return Separation::Unknown;
    }
    let (lo, hi) = row
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
            (l.min(x), h.max(x))
        });
    let (rlo, rhi) = reference
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
            (l.min(x), h.max(x))
        });
    if lo > rhi {
        Separation::Higher
    } else if hi < rlo {
        Separation::Lower
    } else {
        Separation::Within
    }
}

impl Separation {
    fn words(self) -> &'static str {
        match self {
            Separation::Unknown => "one seed, spread unknown",
            Separation::Higher => "higher beyond the seed spread",
            Separation::Lower => "lower beyond the seed spread",
            Separation::Within => "within the seed spread",
        }
    }
}

/// The row a Table 1 row is read against: refined against single sweep, generated inputs
/// against refined (the paper's orderings).
pub fn reference_input(input: Input) -> Option<Input> {
    match input {
        Input::SingleSweep => None,
        Input::Refined => Some(Input::SingleSweep),
        Input::Edm | Input::Flow | Input::Student => Some(Input::Refined),
    }
}

/// What a row's numbers can and cannot show, in words: against its reference row, and why a
/// zero is a zero.
fn row_note(runs: &RowRuns, reference: Option<(Input, &RowRuns)>) -> String {
    let mut parts = Vec::new();
    if let Some((ri, r)) = reference {
        let (m, s) = (
            separation(&runs.map, &r.map),
            separation(&runs.score, &r.score),
        );
        if m == Separation::Unknown && s == Separation::Unknown {
            parts.push(format!("vs {}: {}", ri.heading(), m.words()));
        } else {
            parts.push(format!(
                "vs {}: mAP {}, {} {}",
                ri.heading(),
                m.words(),
                runs.score_name,
                s.words()
            ));
        }
    }
    if runs.map.iter().all(|&v| v == 0.0) {
        parts.push(
            "mAP 0: no class keeps precision above the devkit's 10 % floor beyond 10 % recall"
                .into(),
        );
        if runs.score.iter().all(|&v| v == 0.0) {
            parts.push(format!(
                "{} 0: and every true-positive error term is at its cap of 1",
                runs.score_name
            ));
        }
    }
    parts.join("; ")
}

/// The finished reference row of `row` in the same table (same detector).
fn reference_of<'a>(
    rows: &[Table1Row],
    runs: &'a [Option<RowRuns>],
    row: &Table1Row,
) -> Option<(Input, &'a RowRuns)> {
    let ri = reference_input(row.input)?;
    rows.iter()
        .zip(runs)
        .find(|(o, _)| o.detector == row.detector && o.input == ri)
        .and_then(|(_, o)| o.as_ref().map(|o| (ri, o)))
}

/// Table 1: detector x input, each row the mean +- std over its seeds.
fn table1(
    work: &Path,
    name: &str,
    title: &str,
    rows: &[Table1Row],
    prefix: &[(String, String)],
) -> Result<Table> {
    let mut t = Table {
        name: name.into(),
        title: title.into(),
        columns: prefix
            .iter()
            .map(|p| p.0.clone())
            .chain(
                [
                    "detector",
                    "input",
                    "seeds",
                    "mAP",
                    "mAP std",
                    "score",
                    "score std",
                    "score name",
                    "what the row shows",
                    "paper mAP",
                    "paper score",
                ]
                .map(String::from),
            )
            .collect(),
        rows: Vec::new(),
        timing: false,
    };
    let runs: Vec<Option<RowRuns>> = rows
        .iter()
        .map(|r| row_runs(work, r))
        .collect::<Result<_>>()?;
    for (row, r) in rows.iter().zip(&runs) {
        let mut cells: Vec<Cell> = prefix.iter().map(|p| text(p.1.clone())).collect();
        cells.extend([
            text(row.detector.clone()),
            text(row.input.heading()),
            Cell::Num(row.stages.len() as f64, 0),
        ]);
        let Some(r) = r else {
            cells.extend([text(PENDING), text(""), text(PENDING), text(""), text("")]);
            cells.extend([text(""), num(None, 4), num(None, 4)]);
            t.rows.push(cells);
            continue;
        };
        let reference = reference_of(rows, &runs, row);
        let paper = paper_table1(&r.score_name, &r.arch, row.input);
        let (m, ms) = mean_std(&r.map);
        let (sc, ss) = mean_std(&r.score);
        cells.extend([
            Cell::Num(m, 4),
            Cell::Num(ms, 4),
            Cell::Num(sc, 4),
            Cell::Num(ss, 4),
            text(r.score_name.clone()),
            text(row_note(r, reference)),
            num(paper.map(|p| p.0), 4),
            num(paper.map(|p| p.1), 4),
        ]);
        t.rows.push(cells);
    }
    Ok(t)
}

/// How many Table 1 rows with a reference row separate from it beyond the seed spread (in mAP
/// or in the score), how many do not, and how many have one seed: `(separated, within,
/// unknown)`; `None` while a row is pending.
pub fn table1_separations(
    work: &Path,
    rows: &[Table1Row],
) -> Result<Option<(usize, usize, usize)>> {
    let runs: Vec<Option<RowRuns>> = rows
        .iter()
        .map(|r| row_runs(work, r))
        .collect::<Result<_>>()?;
    let mut counts = (0, 0, 0);
    for (row, r) in rows.iter().zip(&runs) {
        let Some(r) = r else { return Ok(None) };
        let Some((_, o)) = reference_of(rows, &runs, row) else {
            continue;
        };
        let (m, s) = (separation(&r.map, &o.map), separation(&r.score, &o.score));
        if m == Separation::Unknown {
            counts.2 += 1;
        } else if matches!(m, Separation::Higher | Separation::Lower)
            || matches!(s, Separation::Higher | Separation::Lower)
        {
            counts.0 += 1;
        } else {
            counts.1 += 1;
        }
    }
    Ok(Some(counts))
}

const PAPER_TABLE2: [(&str, &str, f64, f64); 4] = [
    ("unsupported ratio", "unsupported_ratio", 0.4349, 0.4118),
    ("F-score", "f_score", 0.6648, 0.6781),
    ("FG / box", "fg_per_box", 12.1246, 12.4612),
    ("FG ratio", "fg_ratio", 0.0174, 0.0199),
];

/// Table 2, `None` while its stage has not finished.
fn table2(work: &Path, stage: &str) -> Result<Option<Table>> {
    let Some(r) = stage_result(work, stage)? else {
        return Ok(None);
    };
    let mut t = Table {
        name: "table2".into(),
        title: format!(
            "Table 2: input quality over {} keyframes of {} (paper: accumulated -> + validation for the first two, ego-motion aligned -> + compensation for the last two)",
            f(&r, "keyframes").unwrap_or(0.0),
            get(&r, "split").and_then(Json::as_str).unwrap_or("?")
        ),
        columns: [
            "metric",
            "accumulated",
            "+ validation",
            "+ compensation",
            "paper before",
            "paper after",
        ]
        .map(String::from)
        .to_vec(),
        rows: Vec::new(),
        timing: false,
    };
    for (label, key, p0, p1) in PAPER_TABLE2 {
        t.rows.push(vec![
            text(label),
            num(f(&r, &format!("accumulated.{key}")), 4),
            num(f(&r, &format!("validated.{key}")), 4),
            num(f(&r, &format!("compensated.{key}")), 4),
            Cell::Num(p0, 4),
            Cell::Num(p1, 4),
        ]);
    }
    Ok(Some(t))
}

/// The rows one generator's enhance record gives Table 3.
struct Table3Rows {
    /// `P~ + F^` and `F^` alone.
    generated: [Vec<Cell>; 2],
    /// The condition alone, `P~`.
    condition: Vec<Cell>,
    /// Perfect views through the same recovery: `P~ + F^` and `F^` alone (none in records
    /// written before the oracle was scored).
    oracle: Option<[Vec<Cell>; 2]>,
}

/// The metric cells of one scored set (a `MeanMetrics` record): CD, CD-L2, HD, F at 0.25,
/// 0.5 and 1 m.
fn metric_cells(m: Option<&Json>) -> Vec<Cell> {
    let m = m.cloned().unwrap_or(Json::Null);
    let fk = |k: usize| {
        get(&m, "f_at")
            .and_then(|a| a.get(k))
            .and_then(Json::as_f64)
    };
    vec![
        num(f(&m, "chamfer"), 3),
        num(f(&m, "chamfer_l2"), 3),
        num(f(&m, "hausdorff"), 3),
        num(fk(0), 4),
        num(fk(1), 4),
        num(fk(2), 4),
    ]
}

/// One generator's Table 3 rows from its enhance record.
fn table3_row(r: &Json, g: Input, row: usize) -> Table3Rows {
    let split = get(r, "eval_split").and_then(Json::as_str).unwrap_or("val");
    let rep = get(r, &format!("reports.{split}"))
        .cloned()
        .unwrap_or(Json::Null);
    let q = get(&rep, &format!("quality.{row}"))
        .cloned()
        .unwrap_or(Json::Null);
    let res = f(&rep, "resolution");
    let nfe = f(r, "nfe");
    let rec = get(&q, "recovery");
    let recovery = format!(
        "threshold {}, filling {}, skip explained {}",
        rec.and_then(|x| x.get("threshold"))
            .map_or("?".into(), |v| v.to_string()),
        rec.and_then(|x| x.get("filling"))
            .map_or("?".into(), |v| v.to_string().trim_matches('"').to_string()),
        rec.and_then(|x| x.get("skip_explained"))
            .map_or("?".into(), |v| v.to_string()),
    );
    let paper = match g {
        Input::Edm => (Some(0.0974), Some(4.4692), Some(0.9047)),
        Input::Student => (Some(0.1689), Some(7.6858), Some(0.8140)),
        _ => (None, None, None),
    };
    let px = res.map_or("?".into(), |v| format!("{v}"));
    let label = format!(
        "{} ({px} px, NFE {})",
        g.heading().trim_start_matches("+ "),
        nfe.map_or("?".into(), |v| format!("{v}"))
    );
    let row = |setting: String,
               recovery: &str,
               scored: &str,
               m: Option<&Json>,
               points: Option<f64>,
               paper: (Option<f64>, Option<f64>, Option<f64>)| {
        let mut cells = vec![text(setting), text(recovery), text(scored)];
        cells.extend(metric_cells(m));
        cells.push(num(points, 0));
        cells.extend([num(paper.0, 4), num(paper.1, 4), num(paper.2, 4)]);
        cells
    };
    let none = (None, None, None);
    let points = f(&q, "generated_per_frame");
    let generated = [
        row(
            label.clone(),
            &recovery,
            "P~ + F^",
            get(&q, "summary.generated"),
            points,
            paper,
        ),
        row(
            label,
            &recovery,
            "F^ alone",
            get(&q, "summary.generated_only"),
            points,
            none,
        ),
    ];
    let condition = row(
        "condition alone (refined cloud)".into(),
        "-",
        "P~",
        get(&q, "summary.condition"),
        Some(0.0),
        none,
    );
    let oracle = get(&q, "oracle").filter(|o| !o.is_null()).map(|o| {
        let label = format!("oracle: perfect views ({px} px)");
        let points = f(o, "generated_per_frame");
        [
            row(
                label.clone(),
                &recovery,
                "P~ + F^",
                get(o, "summary.generated"),
                points,
                none,
            ),
            row(
                label,
                &recovery,
                "F^ alone",
                get(o, "summary.generated_only"),
                points,
                none,
            ),
        ]
    });
    Table3Rows {
        generated,
        condition,
        oracle,
    }
}

const TABLE3_COLUMNS: [&str; 13] = [
    "setting",
    "recovery",
    "scored",
    "CD",
    "CD-L2",
    "HD",
    "F@0.25",
    "F@0.5",
    "F@1.0",
    "generated points / keyframe",
    "paper CD",
    "paper HD",
    "paper F-score",
];

fn table3(
    work: &Path,
    name: &str,
    title: &str,
    rows: &[(Input, String, usize)],
    prefix: &[(String, String)],
    with_condition: bool,
) -> Result<Table> {
    let mut t = Table {
        name: name.into(),
        title: title.into(),
        columns: prefix
            .iter()
            .map(|p| p.0.clone())
            .chain(TABLE3_COLUMNS.map(String::from))
            .collect(),
        rows: Vec::new(),
        timing: false,
    };
    let pre = |cells: Vec<Cell>| -> Vec<Cell> {
        prefix
            .iter()
            .map(|p| text(p.1.clone()))
            .chain(cells)
            .collect()
    };
    let mut oracles: Vec<Vec<String>> = Vec::new();
    for (k, (g, stage, row)) in rows.iter().enumerate() {
        let Some(r) = stage_result(work, stage)? else {
            let mut cells = vec![text(g.heading().trim_start_matches("+ ")), text(PENDING)];
            cells.extend((2..TABLE3_COLUMNS.len()).map(|_| num(None, 0)));
            t.rows.push(pre(cells));
            continue;
        };
        let rows3 = table3_row(&r, *g, *row);
        if with_condition && k == 0 {
            t.rows.push(pre(rows3.condition));
        }
        // Each distinct oracle once, before the first generator that has it (the same
        // resolution and recovery give the same perfect-view rows).
        for o in rows3.oracle.into_iter().flatten() {
            let o = pre(o);
            let shown: Vec<String> = o.iter().map(Cell::md).collect();
            if !oracles.contains(&shown) {
                oracles.push(shown);
                t.rows.push(o);
            }
        }
        t.rows.extend(rows3.generated.map(&pre));
    }
    Ok(t)
}

fn runtime(work: &Path, rows: &Rows) -> Result<Option<Table>> {
    let mut t = Table {
        name: "runtime".into(),
        title: "Runtime per keyframe (this machine; the paper's figures are an RTX 4090's)".into(),
        columns: ["stage", "median ms", "p95 ms", "GFLOPs", "paper ms"]
            .map(String::from)
            .to_vec(),
        rows: Vec::new(),
        timing: true,
    };
    for (g, stage) in &rows.generators {
        let Some(r) = stage_result(work, stage)? else {
            continue;
        };
        let paper = match g {
            Input::Edm => Some(5009.0),
            Input::Student => Some(69.0),
            _ => None,
        };
        t.rows.push(vec![
            text(format!(
                "generator {} sampling, NFE {} (3 views)",
                g.name(),
                f(&r, "nfe").unwrap_or(f64::NAN)
            )),
            num(None, 0),
            num(None, 0),
            num(f(&r, "gflops_per_keyframe"), 1),
            num(paper, 0),
        ]);
    }
    for (g, stage, _) in &rows.table3 {
        let Some(r) = stage_result(work, stage)? else {
            continue;
        };
        let split = get(&r, "eval_split")
            .and_then(Json::as_str)
            .unwrap_or("val")
            .to_string();
        if let Some(ms) = f(&r, &format!("reports.{split}.sample_ms_per_frame")) {
            for row in t.rows.iter_mut() {
                if let Cell::Text(s) = &row[0]
                    && s.starts_with(&format!("generator {} ", g.name()))
                {
                    row[1] = Cell::Num(ms, 0);
                }
            }
        }
    }
    if let Some(stage) = &rows.runtime
        && let Some(r) = stage_result(work, stage)?
    {
        if let Some(cpu) = get(&r, "cpu").and_then(Json::as_str) {
            let threads = f(&r, "threads").unwrap_or(f64::NAN);
            t.title = format!(
                "Runtime per keyframe ({cpu}, {threads} threads; the paper's figures are an RTX 4090's)"
            );
        }
        let paper = |s: &str| match s {
            "generator" => Some(69.0),
            "detector" => Some(43.0),
            _ => None,
        };
        // The paced run (release to boxes at the sensor's period) is the latency a deployed
        // pipeline sees; records written before it existed have only the queued run.
        let paced = get(&r, "paced").filter(|p| !p.is_null());
        let latency = paced.unwrap_or(&r["report"]);
        if let Some(p) = paced {
            t.rows.push(vec![
                text(format!(
                    "infer: latency per keyframe, released every {} ms (release to boxes)",
                    f(p, "period_ms").unwrap_or(f64::NAN)
                )),
                num(f(p, "end_to_end_median_ms"), 1),
                num(f(p, "end_to_end_p95_ms"), 1),
                num(None, 0),
                Cell::Num(154.0, 0),
            ]);
        }
        if let Some(Json::Array(stages)) = get(latency, "stages") {
            for s in stages {
                let name = s.get("stage").and_then(Json::as_str).unwrap_or("?");
                t.rows.push(vec![
                    text(format!("infer: {name}")),
                    num(s.get("median_ms").and_then(Json::as_f64), 1),
                    num(s.get("p95_ms").and_then(Json::as_f64), 1),
                    num(None, 0),
                    num(paper(name), 0),
                ]);
            }
        }
        t.rows.push(vec![
            text("infer: sum of stage medians"),
            num(f(latency, "sum_of_stages_ms"), 1),
            num(None, 1),
            num(None, 0),
            Cell::Num(154.0, 0),
        ]);
        t.rows.push(vec![
            text("infer: end to end, all keyframes released at once (throughput-bound, queued)"),
            num(f(&r, "report.end_to_end_median_ms"), 1),
            num(f(&r, "report.end_to_end_p95_ms"), 1),
            num(None, 0),
            num(None, 0),
        ]);
        t.rows.push(vec![
            text("infer: wall time per keyframe (1 / throughput)"),
            num(f(&r, "report.wall_ms_per_keyframe"), 1),
            num(None, 1),
            num(None, 0),
            num(None, 0),
        ]);
    }
    Ok((!t.rows.is_empty()).then_some(t))
}

fn slug(s: &str) -> String {
    let mut out: String = s
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect();
    while out.contains("--") {
        out = out.replace("--", "-");
    }
    out.trim_matches('-').chars().take(40).collect()
}

/// Rows of `tables` with a cell still pending.
pub fn pending_rows(tables: &[Table]) -> usize {
    tables
        .iter()
        .flat_map(|t| &t.rows)
        .filter(|r| r.iter().any(|c| matches!(c, Cell::Text(s) if s == PENDING)))
        .count()
}

/// Every table of a plan, from the stored results; rows whose stages have not finished say
/// [`PENDING`] (Table 2 and the runtime rows are left out until theirs have).
pub fn build_all(work: &Path, plan: &PlanRecord) -> Result<Vec<Table>> {
    let mut out = Vec::new();
    let b = &plan.base;
    if !b.table1.is_empty() {
        out.push(table1(
            work,
            "table1",
            "Table 1: detection (mAP and NDS / ODS on the validation split)",
            &b.table1,
            &[],
        )?);
    }
    if let Some(s) = &b.table2
        && let Some(t) = table2(work, s)?
    {
        out.push(t);
    }
    if !b.table3.is_empty() {
        out.push(table3(
            work,
            "table3",
            "Table 3: generated foreground vs the pseudo-radar target (validation split)",
            &b.table3,
            &[],
            true,
        )?);
    }
    if let Some(t) = runtime(work, b)? {
        out.push(t);
    }
    for (i, s) in plan.sweeps.iter().enumerate() {
        let name = format!("sweep-{}-{}", i + 1, slug(&s.name));
        let title = format!("Sweep {}: {}", i + 1, s.name);
        let keys: Vec<String> = s
            .runs
            .first()
            .map(|r| r.values.iter().map(|v| v.0.clone()).collect())
            .unwrap_or_default();
        let mut t = Table {
            name: name.clone(),
            title: title.clone(),
            columns: Vec::new(),
            rows: Vec::new(),
            timing: false,
        };
        for run in &s.runs {
            let prefix: Vec<(String, String)> = run
                .values
                .iter()
                .map(|(k, v)| {
                    // Strings without their TOML quotes; numbers and booleans as written.
                    let shown = v.as_str().map_or_else(|| v.to_string(), str::to_string);
                    (k.clone(), shown)
                })
                .collect();
            let part = match s.table {
                SweepTable::Table1 => table1(work, &name, &title, &run.rows.table1, &prefix)?,
                SweepTable::Table3 => {
                    table3(work, &name, &title, &run.rows.table3, &prefix, false)?
                }
                SweepTable::Table2 => {
                    let stage = run
                        .rows
                        .table2
                        .as_ref()
                        .context("sweep run without a quality stage")?;
                    let r = stage_result(work, stage)?;
                    let mut row: Vec<Cell> = prefix.iter().map(|p| text(p.1.clone())).collect();
                    for (_, key, _, _) in PAPER_TABLE2 {
                        row.push(match &r {
                            Some(r) => num(f(r, &format!("compensated.{key}")), 4),
                            None => text(PENDING),
                        });
                    }
                    Table {
                        name: name.clone(),
                        title: format!(
                            "{title} (refined cloud: validation and compensation as configured)"
                        ),
                        columns: keys
                            .iter()
                            .cloned()
                            .chain(PAPER_TABLE2.iter().map(|p| p.0.to_string()))
                            .collect(),
                        rows: vec![row],
                        timing: false,
                    }
                }
            };
            t.title = part.title;
            t.columns = part.columns;
            t.rows.extend(part.rows);
        }
        out.push(t);
    }
    Ok(out)
}

/// Writes every table as `<dir>/<name>.{md,csv,json}` and all of them as `<dir>/tables.md`;
/// the Markdown of all.
/// What the run's tables can show, in plain sentences: how many Table 1 rows differ from
/// their reference row beyond the seed spread, then the experiment file's `note`. Empty when
/// there is nothing to say.
pub fn verdict(work: &Path, plan: &PlanRecord) -> Result<String> {
    let mut out = Vec::new();
    if let Some((sep, within, unknown)) = table1_separations(work, &plan.base.table1)? {
        let n = sep + within + unknown;
        if n > 0 {
            out.push(format!(
                "Table 1: of the {n} rows read against a reference row (refined against single \
                 sweep, generated inputs against refined), {sep} differ from it beyond the seed \
                 spread, {within} do not, and {unknown} have a single seed on one side, so \
                 their spread is unknown."
            ));
        }
    }
    if let Some(n) = &plan.note {
        out.push(n.trim().to_string());
    }
    Ok(out.join("\n"))
}

/// Writes every table as `<dir>/<name>.{md,csv,json}` and all of them, then `verdict`, as
/// `<dir>/tables.md`; the Markdown of all.
pub fn write_all_with(dir: &Path, tables: &[Table], verdict: &str) -> Result<String> {
    let mut all = write_all(dir, tables)?;
    if !verdict.is_empty() {
        all += &format!("### What these tables show\n\n{verdict}\n");
        write_atomic(&dir.join("tables.md"), all.as_bytes())?;
    }
    Ok(all)
}

pub fn write_all(dir: &Path, tables: &[Table]) -> Result<String> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut all = String::new();
    for t in tables {
        let md = t.markdown();
        write_atomic(&dir.join(format!("{}.md", t.name)), md.as_bytes())?;
        write_atomic(&dir.join(format!("{}.csv", t.name)), t.csv().as_bytes())?;
        write_atomic(
            &dir.join(format!("{}.json", t.name)),
            serde_json::to_string_pretty(&t.json())?.as_bytes(),
        )?;
        all += &md;
        all += "\n";
    }
    write_atomic(&dir.join("tables.md"), all.as_bytes())?;
    Ok(all)
}
