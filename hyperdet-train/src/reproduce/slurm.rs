//! `hyperdet reproduce EXPERIMENT.toml --executor slurm`: every stage that is not done becomes
//! one `sbatch` job, dependent (`afterok`) on the jobs of its inputs, and a last job renders
//! the tables and figures.
//!
//! A stage's job runs `hyperdet reproduce EXPERIMENT.toml --slurm-job <stage>`: the experiment
//! planned again on the node, the one stage run by the same code as the local executor
//! ([`super::exec::run`], resuming from its checkpoint or cache), its `done.json` written last.
//! So a stage's output is the same whichever executor ran it, given the same thread count (the
//! job exports `RAYON_NUM_THREADS` = its `--cpus-per-task`).
//!
//! Each stage directory keeps its job's record (`slurm.json`: job id, script, log, the jobs it
//! waited for, earlier attempts), its script (`slurm-job.sh`) and one log per attempt
//! (`slurm-<job id>.log`); the tables job's are in the run directory. A rerun asks the
//! scheduler (`squeue`, then `sacct` where accounting is on) about every recorded job and
//! submits only the stages that are neither done nor queued or running; submissions to one work
//! directory take a lock (`<work_dir>/.slurm-submit.lock`), so two at once never submit a stage
//! twice.

use super::exec;
use super::experiment::Experiment;
use super::plan::{PlanRecord, Planner, Stage};
use super::slurm_section::{JobResources, SlurmSection, TABLES_JOB};
use super::{ReproduceArgs, plan_of, render_outputs, run_dir, write_plan};
use anyhow::{Context, Result, bail};
use hyperdet_data::atomic::write_atomic;
use hyperdet_data::hash::fnv1a_hex;
use serde::{Deserialize, Serialize};
use serde_json::{Value as Json, json};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// A stage's (or the tables job's) job record: `slurm.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct JobRecord {
    pub job_id: String,
    pub script: PathBuf,
    pub log: PathBuf,
    /// The jobs it waits for (`afterok`).
    #[serde(default)]
    pub after: Vec<String>,
    /// Earlier attempts' job ids (their logs stay beside this one's).
    #[serde(default)]
    pub earlier: Vec<String>,
    pub submitted_unix: u64,
}

pub fn record_path(dir: &Path) -> PathBuf {
    dir.join("slurm.json")
}

fn read_record(dir: &Path) -> Result<Option<JobRecord>> {
    let p = record_path(dir);
    match std::fs::read(&p) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| format!("reading {}", p.display())),
        Ok(b) => Ok(Some(
            serde_json::from_slice(&b).with_context(|| format!("parsing {}", p.display()))?,
        )),
    }
}

/// What the scheduler says of a job.
#[derive(Debug, Clone, PartialEq)]
pub struct JobInfo {
    /// `PENDING`, `RUNNING`, `COMPLETED`, `FAILED`, `CANCELLED`, `TIMEOUT`, ...
    pub state: String,
    pub reason: String,
}

/// Where a stage (or the tables job) stands.
#[derive(Debug, Clone, PartialEq)]
pub enum State {
    Done,
    Queued {
        job: String,
        reason: String,
    },
    Running {
        job: String,
        log: PathBuf,
    },
    Failed {
        job: String,
        state: String,
        reason: String,
        log: PathBuf,
    },
    /// Not submitted (or an earlier job's record is unreadable): why it must run.
    ToSubmit(String),
}

impl State {
    pub fn word(&self) -> &'static str {
        match self {
            State::Done => "done",
            State::Queued { .. } => "queued",
            State::Running { .. } => "running",
            State::Failed { .. } => "failed",
            State::ToSubmit(_) => "to submit",
        }
    }

    pub fn describe(&self) -> String {
        match self {
            State::Done => "done".into(),
            State::Queued { job, reason } => format!("queued (job {job}, {reason})"),
            State::Running { job, log } => format!("running (job {job}, log {})", log.display()),
            State::Failed {
                job,
                state,
                reason,
                log,
            } => format!(
                "failed (job {job} {state}, reason {reason}; log {}): a rerun resubmits it",
                log.display()
            ),
            State::ToSubmit(why) => format!("to submit ({why})"),
        }
    }

    /// Queued or running: a job that may still complete.
    pub fn live_job(&self) -> Option<&str> {
        match self {
            State::Queued { job, .. } | State::Running { job, .. } => Some(job),
            _ => None,
        }
    }
}

fn run_tool(cmd: &mut Command) -> Result<std::process::Output> {
    let name = cmd.get_program().to_string_lossy().into_owned();
    cmd.output().with_context(|| {
        format!("running {name} (the Slurm client commands must be on PATH for --executor slurm)")
    })
}

/// The scheduler's view of `ids`: `squeue` (jobs it still holds, finished ones included), then
/// `sacct` for the rest where accounting is on. Ids it knows nothing of are left out.
pub fn query(ids: &[String]) -> Result<HashMap<String, JobInfo>> {
    let mut out = HashMap::new();
    if ids.is_empty() {
        return Ok(out);
    }
    let o = run_tool(
        Command::new("squeue")
            .args(["-h", "-t", "all", "-o", "%i|%T|%r", "-j"])
            .arg(ids.join(",")),
    )?;
    let err = String::from_utf8_lossy(&o.stderr);
    if !o.status.success() && !err.contains("Invalid job id") {
        bail!("squeue failed: {}", err.trim());
    }
    for line in String::from_utf8_lossy(&o.stdout).lines() {
        let f: Vec<&str> = line.trim().split('|').collect();
        if f.len() >= 3 {
            out.insert(
                f[0].to_string(),
                JobInfo {
                    state: f[1].to_string(),
                    reason: f[2].to_string(),
                },
            );
        }
    }
    let rest: Vec<&String> = ids.iter().filter(|i| !out.contains_key(*i)).collect();
    if !rest.is_empty()
        && let Ok(o) = Command::new("sacct")
            .args(["-n", "-X", "-P", "-o", "JobIDRaw,State,Reason", "-j"])
            .arg(
                rest.iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(","),
            )
            .output()
        && o.status.success()
    {
        for line in String::from_utf8_lossy(&o.stdout).lines() {
            let f: Vec<&str> = line.trim().split('|').collect();
            if f.len() >= 3 && !out.contains_key(f[0]) {
                out.insert(
                    f[0].to_string(),
                    JobInfo {
                        // `CANCELLED by 1000`
                        state: f[1].split_whitespace().next().unwrap_or("").to_string(),
                        reason: f[2].to_string(),
                    },
                );
            }
        }
    }
    Ok(out)
}

/// Whether a stage directory's `done.json` holds `key` (any readable record where `key` is
/// `None`: a run directory's `plan.json` names stages without their keys).
fn is_done(dir: &Path, key: Option<&Json>) -> bool {
    let Ok(bytes) = std::fs::read(exec::record_path(dir)) else {
        return false;
    };
    match serde_json::from_slice::<Json>(&bytes) {
        Err(_) => false,
        Ok(r) => key.is_none_or(|k| r.get("key") == Some(k)),
    }
}

/// The state of a job-run unit from its record and the scheduler's answers; `done` is checked
/// after the scheduler was asked, so a job that finishes in between reads as done.
fn classify(
    done: impl Fn() -> bool,
    rec: Option<&JobRecord>,
    info: &HashMap<String, JobInfo>,
    not_submitted: impl Fn() -> String,
) -> State {
    if done() {
        return State::Done;
    }
    let Some(rec) = rec else {
        return State::ToSubmit(not_submitted());
    };
    let job = rec.job_id.clone();
    match info.get(&job) {
        None => State::Failed {
            job,
            state: "ended".into(),
            reason: "no longer known to the scheduler, and the stage is not done".into(),
            log: rec.log.clone(),
        },
        Some(i) => match i.state.as_str() {
            "PENDING" | "CONFIGURING" | "REQUEUED" | "REQUEUE_HOLD" | "REQUEUE_FED"
            | "RESIZING" | "SUSPENDED" | "STOPPED" => State::Queued {
                job,
                reason: i.reason.clone(),
            },
            "RUNNING" | "COMPLETING" | "STAGE_OUT" | "SIGNALING" => State::Running {
                job,
                log: rec.log.clone(),
            },
            "COMPLETED" => State::Failed {
                job,
                state: "COMPLETED".into(),
                reason: "the job ended without the stage's done.json".into(),
                log: rec.log.clone(),
            },
            s => State::Failed {
                job,
                state: s.to_string(),
                reason: i.reason.clone(),
                log: rec.log.clone(),
            },
        },
    }
}

/// The stage directories of a plan, by name.
fn stage_dir(work: &Path, name: &str) -> PathBuf {
    work.join("stages").join(name)
}

/// The hash of a plan (which stages, which rows): the tables job's rendered marker names it.
fn plan_hash(rec: &PlanRecord) -> Result<String> {
    Ok(fnv1a_hex(serde_json::to_string(rec)?.as_bytes()))
}

fn rendered_path(run: &Path) -> PathBuf {
    run.join("slurm-rendered.json")
}

/// Every stage's state and the tables job's, from one look at the queue.
pub struct Snapshot {
    pub stages: Vec<State>,
    pub tables: State,
}

/// The states of `stages` (`(directory name, label, key)`; no key: any `done.json`) and of
/// the tables job of the run directory `run`. `None` where no job was ever recorded and
/// `always` is false (a local run: nothing to say).
pub fn snapshot(
    work: &Path,
    run: &Path,
    rec: &PlanRecord,
    keys: Option<&[Json]>,
    always: bool,
) -> Result<Option<Snapshot>> {
    let mut records = Vec::new();
    for (name, _) in &rec.stages {
        records.push(read_record(&stage_dir(work, name))?);
    }
    let tables_rec = read_record(run)?;
    if !always && tables_rec.is_none() && records.iter().all(Option::is_none) {
        return Ok(None);
    }
    let ids: Vec<String> = records
        .iter()
        .chain(std::iter::once(&tables_rec))
        .flatten()
        .map(|r| r.job_id.clone())
        .collect();
    let info = query(&ids)?;
    let stages = rec
        .stages
        .iter()
        .zip(&records)
        .enumerate()
        .map(|(i, ((name, _), r))| {
            let dir = stage_dir(work, name);
            classify(
                || is_done(&dir, keys.map(|k| &k[i])),
                r.as_ref(),
                &info,
                || {
                    if dir.exists() {
                        "started before, not finished: resumes".into()
                    } else {
                        "new".into()
                    }
                },
            )
        })
        .collect();
    let hash = plan_hash(rec)?;
    let tables = classify(
        || {
            std::fs::read(rendered_path(run))
                .ok()
                .and_then(|b| serde_json::from_slice::<Json>(&b).ok())
                .is_some_and(|r| r.get("plan").and_then(Json::as_str) == Some(hash.as_str()))
        },
        tables_rec.as_ref(),
        &info,
        || "after every stage".into(),
    );
    Ok(Some(Snapshot { stages, tables }))
}

/// One line per stage (and one for the tables job): number, label, state, directory.
pub fn render_states(rec: &PlanRecord, work: &Path, run: &Path, s: &Snapshot) -> String {
    let n = rec.stages.len();
    let w = rec.stages.iter().map(|s| s.1.len()).max().unwrap_or(0);
    let mut out = String::new();
    for (i, ((name, label), st)) in rec.stages.iter().zip(&s.stages).enumerate() {
        out += &format!(
            "[{:>2}/{n}] {label:<w$}  {:<50}  {}\n",
            i + 1,
            st.describe(),
            stage_dir(work, name).display()
        );
    }
    let tables = match &s.tables {
        State::Done => "written".to_string(),
        st => st.describe(),
    };
    out += &format!(
        "[tables] {:<w$}  {tables:<50}  {}\n",
        "tables and figures",
        run.display()
    );
    out
}

fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', r"'\''"))
}

fn absolute(p: &Path) -> Result<PathBuf> {
    std::path::absolute(p).with_context(|| format!("resolving {}", p.display()))
}

/// The batch script of one job: its resources as `#SBATCH` lines, the log per attempt in `dir`,
/// the working directory of the submission, and the `hyperdet` command.
fn script(
    name: &str,
    what: &str,
    dir: &Path,
    cwd: &Path,
    r: &JobResources,
    command: &[String],
) -> Result<String> {
    let dir = absolute(dir)?;
    let mut s = String::from("#!/bin/bash\n");
    s += &format!(
        "# {what}: written by `hyperdet reproduce --executor slurm`, which submits it with\n\
         # --dependency=afterok on its inputs' jobs (submitting it by hand once they are done\n\
         # also works). Its log: {}/slurm-<job id>.log\n",
        dir.display()
    );
    let mut opt = |o: String| s += &format!("#SBATCH {o}\n");
    opt(format!("--job-name=hd-{name}"));
    opt(format!("--output={}/slurm-%j.log", dir.display()));
    opt(format!("--chdir={}", cwd.display()));
    opt("--kill-on-invalid-dep=yes".into());
    opt("--nodes=1".into());
    opt("--ntasks=1".into());
    opt(format!("--cpus-per-task={}", r.cpus));
    opt(format!("--mem={}", r.mem));
    opt(format!("--time={}", r.time));
    if let Some(p) = &r.partition {
        opt(format!("--partition={p}"));
    }
    if let Some(a) = &r.account {
        opt(format!("--account={a}"));
    }
    if r.gpus > 0 {
        opt(format!("--gres=gpu:{}", r.gpus));
    }
    for x in &r.extra {
        opt(x.clone());
    }
    s += "set -eu\n";
    s += &format!("export RAYON_NUM_THREADS={}\n", r.cpus);
    s += "echo \"job $SLURM_JOB_ID on $(hostname) at $(date -u +%FT%TZ), $RAYON_NUM_THREADS threads\"\n";
    s += &format!(
        "exec {}\n",
        command
            .iter()
            .map(|a| quote(a))
            .collect::<Vec<_>>()
            .join(" ")
    );
    Ok(s)
}

/// `sbatch --parsable [--dependency=afterok:...] SCRIPT`: the job id.
fn sbatch(script: &Path, after: &[String]) -> Result<String> {
    let mut c = Command::new("sbatch");
    c.arg("--parsable");
    if !after.is_empty() {
        c.arg(format!("--dependency=afterok:{}", after.join(":")));
    }
    c.arg(script);
    let o = run_tool(&mut c)?;
    if !o.status.success() {
        bail!(
            "sbatch {} failed: {}",
            script.display(),
            String::from_utf8_lossy(&o.stderr).trim()
        );
    }
    let text = String::from_utf8_lossy(&o.stdout);
    let id = text
        .trim()
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_string();
    if id.is_empty() || !id.chars().all(|c| c.is_ascii_digit()) {
        bail!(
            "sbatch {} printed {:?}, not a job id",
            script.display(),
            text.trim()
        );
    }
    Ok(id)
}

fn now_unix() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// Writes `dir`'s script, submits it and records the job; its id.
fn submit(
    dir: &Path,
    script_name: &str,
    text: &str,
    after: Vec<String>,
    earlier: Option<JobRecord>,
) -> Result<String> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = absolute(&dir.join(script_name))?;
    write_atomic(&path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    let id = sbatch(&path, &after)?;
    let mut prior = Vec::new();
    if let Some(e) = earlier {
        prior = e.earlier;
        prior.push(e.job_id);
    }
    let rec = JobRecord {
        log: absolute(&dir.join(format!("slurm-{id}.log")))?,
        job_id: id.clone(),
        script: path,
        after,
        earlier: prior,
        submitted_unix: now_unix(),
    };
    write_atomic(
        &record_path(dir),
        serde_json::to_string_pretty(&rec)?.as_bytes(),
    )
    .with_context(|| format!("writing {}", record_path(dir).display()))?;
    Ok(id)
}

/// An exclusive lock on `<work_dir>/.slurm-submit.lock`, held while it lives.
struct SubmitLock {
    _file: std::fs::File,
}

impl SubmitLock {
    fn take(work: &Path) -> Result<Self> {
        use std::os::fd::AsRawFd;
        std::fs::create_dir_all(work).with_context(|| format!("creating {}", work.display()))?;
        let path = work.join(".slurm-submit.lock");
        let f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let fd = f.as_raw_fd();
        // SAFETY: flock on an open file descriptor this value owns.
        if unsafe { libc::flock(fd, libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            eprintln!(
                "another submission to {} is under way: waiting for it",
                work.display()
            );
            // SAFETY: as above.
            if unsafe { libc::flock(fd, libc::LOCK_EX) } != 0 {
                bail!(
                    "locking {}: {}",
                    path.display(),
                    std::io::Error::last_os_error()
                );
            }
        }
        Ok(Self { _file: f })
    }
}

/// The `hyperdet reproduce` arguments a job repeats (experiment, work dir, data, device).
fn job_command(a: &ReproduceArgs, work: &Path, job: &str) -> Result<Vec<String>> {
    let exe = std::env::current_exe().context("finding the hyperdet binary")?;
    let s = |p: &Path| p.to_string_lossy().into_owned();
    let mut c = vec![
        s(&exe),
        "reproduce".into(),
        s(&a.experiment),
        "--work-dir".into(),
        s(work),
        "--slurm-job".into(),
        job.into(),
    ];
    if let Some(d) = &a.data {
        c.extend(["--data".into(), s(d)]);
    }
    if let Some(d) = a.device {
        c.extend(["--device".into(), d.name().into()]);
    }
    if a.no_figures {
        c.push("--no-figures".into());
    }
    Ok(c)
}

/// `reproduce --executor slurm` (submit; `--dry-run`: show; `--wait`: follow) and
/// `reproduce --slurm-job` (inside a job).
pub fn main(a: &ReproduceArgs) -> Result<()> {
    if let Some(job) = &a.slurm_job {
        return job_main(a, job);
    }
    let (e, p, rec) = plan_of(a)?;
    let slurm = e.file.slurm.clone().unwrap_or_default();
    let device = crate::device::DeviceChoice::resolve(a.device, e.file.device);
    if !device.compiled() {
        // The jobs open it; refused here before anything is submitted.
        crate::device::open(device)?;
    }
    let run = run_dir(&p.work, &e.file.name);
    let keys: Vec<Json> = p.stages.iter().map(|s| s.key.clone()).collect();
    eprintln!(
        "experiment {} ({}): {} stages, {} sweep(s), work dir {}, executor slurm",
        e.file.name,
        a.experiment.display(),
        p.stages.len(),
        rec.sweeps.len(),
        p.work.display()
    );
    if a.dry_run {
        let s = snapshot(&p.work, &run, &rec, Some(&keys), true)?.context("snapshot")?;
        eprint!("{}", render_states(&rec, &p.work, &run, &s));
        return Ok(());
    }
    let submitted = {
        let _lock = SubmitLock::take(&p.work)?;
        write_plan(&run, &rec)?;
        submit_all(a, &e, &p, &rec, &slurm, device, &run)?
    };
    let s = snapshot(&p.work, &run, &rec, Some(&keys), true)?.context("snapshot")?;
    eprint!("{}", render_states(&rec, &p.work, &run, &s));
    eprintln!(
        "submitted {} job(s){}",
        submitted.len(),
        if submitted.is_empty() {
            String::new()
        } else {
            format!(": {}", submitted.join(" "))
        }
    );
    if !a.wait {
        if s.tables != State::Done {
            eprintln!(
                "follow with `hyperdet reproduce {} --executor slurm --dry-run` (or --wait); rerunning this command resubmits what failed",
                a.experiment.display()
            );
        }
        return Ok(());
    }
    wait(&p.work, &run, &rec, &keys, &slurm, s)
}

/// Submits every stage that is neither done nor queued or running, in plan order (inputs
/// first), and the tables job; the new job ids.
fn submit_all(
    a: &ReproduceArgs,
    e: &Experiment,
    p: &Planner,
    rec: &PlanRecord,
    slurm: &SlurmSection,
    device: crate::device::DeviceChoice,
    run: &Path,
) -> Result<Vec<String>> {
    let keys: Vec<Json> = p.stages.iter().map(|s| s.key.clone()).collect();
    let snap = snapshot(&p.work, run, rec, Some(&keys), true)?.context("snapshot")?;
    let cwd = std::env::current_dir().context("the working directory")?;
    let gpu = device != crate::device::DeviceChoice::Cpu;
    let mut jobs: Vec<Option<String>> = Vec::new();
    // Stages (re)submitted in this pass.
    let mut new: Vec<bool> = Vec::new();
    let mut submitted = Vec::new();
    for (st, state) in p.stages.iter().zip(&snap.stages) {
        // A queued job waiting for an input that was just resubmitted waits for that input's
        // failed job: it can never start, so it is replaced by one waiting for the new job.
        let stale = matches!(state, State::Queued { .. }) && st.deps.iter().any(|d| new[*d]);
        if stale && let Some(job) = state.live_job() {
            let _ = Command::new("scancel").arg(job).status();
            eprintln!(
                "cancelled job {job} of stage {}: it waited for a job that failed",
                st.label
            );
        }
        let job = match state {
            State::Done => None,
            State::Queued { job, .. } | State::Running { job, .. } if !stale => Some(job.clone()),
            _ => {
                let after: Vec<String> = st.deps.iter().filter_map(|d| jobs[*d].clone()).collect();
                let text = script(
                    &st.dir_name(),
                    &format!("stage {} ({})", st.label, st.dir_name()),
                    &st.dir,
                    &cwd,
                    &slurm.resources(st.kind, gpu),
                    &job_command(a, &p.work, &st.dir_name())?,
                )?;
                let id = submit(&st.dir, "slurm-job.sh", &text, after, read_record(&st.dir)?)
                    .with_context(|| format!("submitting stage {}", st.label))?;
                submitted.push(id.clone());
                Some(id)
            }
        };
        new.push(job.as_ref().is_some_and(|j| submitted.contains(j)));
        jobs.push(job);
    }
    let live: Vec<String> = jobs.iter().flatten().cloned().collect();
    let resubmit_tables = match &snap.tables {
        // Rendered for this plan, and no stage had to run again.
        State::Done => !submitted.is_empty(),
        State::Queued { job, .. } if !submitted.is_empty() => {
            // It waits for the earlier jobs only: replaced by one that waits for all.
            let _ = Command::new("scancel").arg(job).status();
            eprintln!("cancelled the tables job {job}: replaced by one waiting for the new jobs");
            true
        }
        State::Queued { .. } | State::Running { .. } => false,
        State::Failed { .. } | State::ToSubmit(_) => true,
    };
    if resubmit_tables {
        let text = script(
            &format!("tables-{}", e.file.name),
            &format!("the tables and figures of experiment {}", e.file.name),
            run,
            &cwd,
            &slurm.resources(TABLES_JOB, gpu),
            &job_command(a, &p.work, TABLES_JOB)?,
        )?;
        let id = submit(run, "slurm-tables.sh", &text, live, read_record(run)?)
            .context("submitting the tables job")?;
        submitted.push(id);
    }
    Ok(submitted)
}

/// `--wait`: a line per change of a stage's state until the tables are written (the tables
/// printed) or nothing is left queued or running (an error naming the failed stages).
fn wait(
    work: &Path,
    run: &Path,
    rec: &PlanRecord,
    keys: &[Json],
    slurm: &SlurmSection,
    mut last: Snapshot,
) -> Result<()> {
    let poll = Duration::from_secs_f64(slurm.poll_s.unwrap_or(30.0));
    let t0 = Instant::now();
    let n = rec.stages.len();
    loop {
        if last.tables == State::Done {
            let md = std::fs::read_to_string(run.join("tables").join("tables.md"))
                .with_context(|| format!("reading the tables of {}", run.display()))?;
            println!("{md}");
            eprintln!(
                "tables and figures in {} ({:.0} s waited)",
                run.display(),
                t0.elapsed().as_secs_f64()
            );
            return Ok(());
        }
        let live = last
            .stages
            .iter()
            .chain(std::iter::once(&last.tables))
            .any(|s| s.live_job().is_some());
        if !live {
            let failed: Vec<String> = rec
                .stages
                .iter()
                .zip(&last.stages)
                .chain(std::iter::once((
                    &("".to_string(), "tables and figures".to_string()),
                    &last.tables,
                )))
                .filter(|(_, s)| !matches!(s, State::Done))
                .map(|((_, label), s)| format!("{label}: {}", s.describe()))
                .collect();
            bail!(
                "nothing is left queued or running and the tables are not written; {}",
                failed.join("; ")
            );
        }
        std::thread::sleep(poll);
        let now = snapshot(work, run, rec, Some(keys), true)?.context("snapshot")?;
        for (i, (a, b)) in last.stages.iter().zip(&now.stages).enumerate() {
            if a.word() != b.word() {
                eprintln!(
                    "[{:>2}/{n}] {}: {} -> {}  [{:.0} s]",
                    i + 1,
                    rec.stages[i].1,
                    a.word(),
                    b.describe(),
                    t0.elapsed().as_secs_f64()
                );
            }
        }
        if last.tables.word() != now.tables.word() {
            eprintln!(
                "[tables] tables and figures: {} -> {}  [{:.0} s]",
                last.tables.word(),
                match &now.tables {
                    State::Done => "written".into(),
                    s => s.describe(),
                },
                t0.elapsed().as_secs_f64()
            );
        }
        last = now;
    }
}

/// Inside a job: one stage (its inputs must be done), or the tables and figures.
fn job_main(a: &ReproduceArgs, job: &str) -> Result<()> {
    let (e, p, rec) = plan_of(a)?;
    let device = crate::device::DeviceChoice::resolve(a.device, e.file.device);
    let run = run_dir(&p.work, &e.file.name);
    if job == TABLES_JOB {
        let missing: Vec<&str> = p
            .stages
            .iter()
            .filter(|s| exec::status(s).is_some())
            .map(|s| s.label.as_str())
            .collect();
        if !missing.is_empty() {
            bail!(
                "the tables job found stages not done: {} (the experiment file changed since the submission?)",
                missing.join(", ")
            );
        }
        write_plan(&run, &rec)?;
        let md = render_outputs(&p.work, &rec, &run, !a.no_figures)?;
        println!("{md}");
        let mut s = format!(
            "run summary (executor slurm): {} stages; each stage's wall time in its job\n",
            p.stages.len()
        );
        for st in &p.stages {
            let wall = std::fs::read(exec::record_path(&st.dir))
                .ok()
                .and_then(|b| serde_json::from_slice::<Json>(&b).ok())
                .and_then(|r| r.get("wall_s").and_then(Json::as_f64));
            let job = read_record(&st.dir)?
                .map(|r| format!("job {}", r.job_id))
                .unwrap_or_else(|| "before".into());
            s += &format!(
                "  {:<40} {:>12} {}\n",
                st.label,
                job,
                wall.map(|w| format!("{w:>8.1} s")).unwrap_or_default()
            );
        }
        s += &format!("tables and figures in {}\n", run.display());
        eprint!("{s}");
        write_atomic(&run.join("summary.txt"), s.as_bytes())?;
        write_atomic(
            &rendered_path(&run),
            serde_json::to_string_pretty(&json!({ "plan": plan_hash(&rec)? }))?.as_bytes(),
        )?;
        return Ok(());
    }
    let Some(st) = p.stages.iter().find(|s| s.dir_name() == job) else {
        bail!(
            "stage {job} is not in the plan of {} (the experiment file changed since the submission?)",
            a.experiment.display()
        );
    };
    run_stage(&p, st, device)
}

fn run_stage(p: &Planner, st: &Stage, device: crate::device::DeviceChoice) -> Result<()> {
    for d in &st.deps {
        let dep = &p.stages[*d];
        if let Some(why) = exec::status(dep) {
            bail!(
                "input stage {} ({}) is not done: {why}",
                dep.label,
                dep.dir.display()
            );
        }
    }
    let why = match exec::status(st) {
        None => {
            eprintln!("stage {} is already done", st.label);
            return Ok(());
        }
        Some(why) => why,
    };
    crate::device::open(device)?;
    eprintln!("stage {} ({why}) -> {}", st.label, st.dir.display());
    let t0 = Instant::now();
    exec::run(st, device)?;
    eprintln!(
        "stage {} done in {:.1} s",
        st.label,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Lines for `hyperdet tables`: each stage's state where any job was ever submitted.
pub fn tables_report(work: &Path, run: &Path, rec: &PlanRecord) -> Result<Option<String>> {
    Ok(snapshot(work, run, rec, None, false)?.map(|s| render_states(rec, work, run, &s)))
}

/// Used only by the unit tests: the per-kind resources table of a `[slurm]` TOML text.
#[cfg(test)]
fn parse(text: &str) -> Result<SlurmSection> {
    let s: SlurmSection = toml::from_str(text)?;
    s.check()?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reproduce::slurm_section::defaults;

    #[test]
    fn resources_come_from_the_kind_then_slurm_then_the_defaults() {
        let s = parse(
            "partition = \"cpu\"\ncpus = 4\nextra = [\"--qos=long\"]\n\
             [train-gen]\npartition = \"gpu\"\ngpus = 2\ntime = \"2-00:00:00\"\nextra = [\"--constraint=a100\"]\n",
        )
        .unwrap();
        let g = s.resources("train-gen", false);
        assert_eq!(g.partition.as_deref(), Some("gpu"));
        assert_eq!((g.cpus, g.gpus), (4, 2));
        assert_eq!(g.time, "2-00:00:00");
        assert_eq!(g.mem, "64G");
        assert_eq!(g.extra, vec!["--qos=long", "--constraint=a100"]);
        let r = s.resources("refine", true);
        assert_eq!(r.partition.as_deref(), Some("cpu"));
        assert_eq!((r.cpus, r.gpus), (4, 0), "refine never asks for a GPU");
        assert_eq!(r.time, "1-00:00:00");
        // A GPU device: the generator and detector stages ask for one GPU by default.
        let d = SlurmSection::default();
        assert_eq!(d.resources("train-det", true).gpus, 1);
        assert_eq!(d.resources("train-det", false).gpus, 0);
        assert_eq!(d.resources("tables", true).gpus, 0);
    }

    #[test]
    fn unknown_keys_and_bad_values_are_errors_naming_them() {
        let e = format!("{:#}", parse("partiton = \"x\"\n").unwrap_err());
        assert!(e.contains("partiton"), "{e}");
        let e = format!("{:#}", parse("[train-gen]\ngpu = 1\n").unwrap_err());
        assert!(e.contains("gpu"), "{e}");
        let e = format!("{:#}", parse("[train_gen]\ngpus = 1\n").unwrap_err());
        assert!(e.contains("train_gen"), "{e}");
        let e = format!("{:#}", parse("[infer]\ncpus = 0\n").unwrap_err());
        assert!(e.contains("slurm.infer.cpus"), "{e}");
        let e = format!("{:#}", parse("extra = [\"qos=long\"]\n").unwrap_err());
        assert!(e.contains("slurm.extra"), "{e}");
        let e = format!(
            "{:#}",
            parse("time = \"1:00\\n#SBATCH --x\"\n").unwrap_err()
        );
        assert!(e.contains("slurm.time"), "{e}");
        let e = format!("{:#}", parse("poll_s = 0\n").unwrap_err());
        assert!(e.contains("poll_s"), "{e}");
    }

    fn rec(job: &str) -> JobRecord {
        JobRecord {
            job_id: job.into(),
            script: "s.sh".into(),
            log: format!("slurm-{job}.log").into(),
            after: vec![],
            earlier: vec![],
            submitted_unix: 0,
        }
    }

    #[test]
    fn scheduler_states_map_to_queued_running_failed_and_done() {
        let mut info = HashMap::new();
        for (id, state, reason) in [
            ("1", "PENDING", "Dependency"),
            ("2", "RUNNING", "None"),
            ("3", "CANCELLED", "DependencyNeverSatisfied"),
            ("4", "COMPLETED", "None"),
            ("5", "TIMEOUT", "TimeLimit"),
        ] {
            info.insert(
                id.to_string(),
                JobInfo {
                    state: state.into(),
                    reason: reason.into(),
                },
            );
        }
        let c = |done: bool, job: Option<&str>| {
            let r = job.map(rec);
            classify(|| done, r.as_ref(), &info, || "new".into())
        };
        assert_eq!(c(true, Some("3")), State::Done);
        assert_eq!(c(false, None), State::ToSubmit("new".into()));
        assert_eq!(
            c(false, Some("1")),
            State::Queued {
                job: "1".into(),
                reason: "Dependency".into()
            }
        );
        assert_eq!(c(false, Some("2")).word(), "running");
        for j in ["3", "4", "5", "99"] {
            let s = c(false, Some(j));
            assert_eq!(s.word(), "failed", "job {j}");
            assert!(s.describe().contains(&format!("slurm-{j}.log")), "{s:?}");
        }
        assert!(
            c(false, Some("5"))
                .describe()
                .contains("TIMEOUT, reason TimeLimit")
        );
    }

    #[test]
    fn the_script_holds_the_resources_the_log_and_a_quoted_command() {
        let d = tempfile::tempdir().unwrap();
        let mut r = defaults("train-det", true);
        r.partition = Some("gpu".into());
        r.extra = vec!["--qos=long".into()];
        let s = script(
            "train-det-00ff",
            "stage x",
            d.path(),
            Path::new("/home/u/exp"),
            &r,
            &["/opt/hyperdet".into(), "it's".into()],
        )
        .unwrap();
        for line in [
            "#SBATCH --cpus-per-task=16\n",
            "#SBATCH --mem=64G\n",
            "#SBATCH --time=3-00:00:00\n",
            "#SBATCH --partition=gpu\n",
            "#SBATCH --gres=gpu:1\n",
            "#SBATCH --qos=long\n",
            "#SBATCH --chdir=/home/u/exp\n",
            "#SBATCH --kill-on-invalid-dep=yes\n",
            "export RAYON_NUM_THREADS=16\n",
            "exec '/opt/hyperdet' 'it'\\''s'\n",
        ] {
            assert!(s.contains(line), "{line} not in\n{s}");
        }
        assert!(s.contains(&format!(
            "#SBATCH --output={}/slurm-%j.log\n",
            d.path().display()
        )));
        // Every #SBATCH line comes before the first command (sbatch stops reading there).
        let first_cmd = s.find("set -eu").unwrap();
        assert!(s.rfind("#SBATCH").unwrap() < first_cmd);
    }
}
