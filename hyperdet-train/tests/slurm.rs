//! `hyperdet reproduce --executor slurm` against a real Slurm: a single-node cluster brought up
//! on loopback from the distribution's packages (munged, slurmctld, slurmd; a minimal
//! `slurm.conf` written here, every daemon and file in a temporary directory, stopped at the
//! end). `experiments/smoke_slurm.toml` runs through it while the same experiment runs locally
//! at the same thread count; Tables 1-3 and the sweep table (their JSON) must be byte-identical.
//! Two submissions at once submit every stage once; a generator training cancelled (`scancel`)
//! after its first checkpoint shows as failed with its log, and a rerun resubmits only it and
//! the stages after it, resumes it from its checkpoint, and ends with the same tables.
//!
//! Skipped, with the reason printed, without root, without the Slurm and munge binaries, or
//! where `HYPERDET_SKIP_SLURM_TEST` is set (`.ci/run` sets it for the workspace step and runs
//! this test in its own step, after installing the packages).

use serde_json::Value;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A binary on PATH or in the sbin directories (where root's tools live).
fn find(bin: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .chain(["/usr/sbin", "/sbin", "/usr/local/sbin"].map(PathBuf::from))
        .map(|d| d.join(bin))
        .find(|p| p.is_file())
}

fn why_skip() -> Option<String> {
    if std::env::var_os("HYPERDET_SKIP_SLURM_TEST").is_some() {
        return Some("HYPERDET_SKIP_SLURM_TEST is set".into());
    }
    // SAFETY: geteuid has no preconditions.
    if unsafe { libc::geteuid() } != 0 {
        return Some("not root (the test cluster's daemons run as root)".into());
    }
    let missing: Vec<&str> = [
        "munged",
        "slurmctld",
        "slurmd",
        "sbatch",
        "squeue",
        "scancel",
    ]
    .into_iter()
    .filter(|b| find(b).is_none())
    .collect();
    if !missing.is_empty() {
        return Some(format!(
            "{} not installed (Debian: apt-get install slurmctld slurmd slurm-client munge)",
            missing.join(", ")
        ));
    }
    None
}

/// A free TCP port on the loopback interface.
fn free_port(taken: &mut Vec<TcpListener>) -> u16 {
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let p = l.local_addr().unwrap().port();
    taken.push(l);
    p
}

/// The cluster: munged, slurmctld and slurmd on 127.0.0.1, everything under `dir`.
struct Cluster {
    dir: tempfile::TempDir,
    conf: PathBuf,
}

impl Cluster {
    fn up() -> Cluster {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        for sub in ["state", "spool", "log"] {
            std::fs::create_dir_all(d.join(sub)).unwrap();
        }
        // munge: its own key, socket, pid and seed files.
        let mut key = vec![0u8; 1024];
        {
            use std::io::Read;
            std::fs::File::open("/dev/urandom")
                .and_then(|mut f| f.read_exact(&mut key))
                .unwrap();
        }
        let keyf = d.join("munge.key");
        std::fs::write(&keyf, &key).unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&keyf, std::fs::Permissions::from_mode(0o400)).unwrap();
        let sock = d.join("munge.socket");
        let st = Command::new(find("munged").unwrap())
            .arg("--force")
            .arg(format!("--socket={}", sock.display()))
            .arg(format!("--key-file={}", keyf.display()))
            .arg(format!("--log-file={}", d.join("log/munged.log").display()))
            .arg(format!("--pid-file={}", d.join("munged.pid").display()))
            .arg(format!("--seed-file={}", d.join("munged.seed").display()))
            .arg("--origin=127.0.0.1")
            .status()
            .unwrap();
        assert!(st.success(), "munged did not start");
        let mut held = Vec::new();
        let (ctld_port, d_port) = (free_port(&mut held), free_port(&mut held));
        drop(held);
        let mut host = [0u8; 256];
        // SAFETY: the buffer is 256 bytes long and gethostname writes at most that.
        unsafe { libc::gethostname(host.as_mut_ptr().cast(), host.len()) };
        let host = String::from_utf8_lossy(&host[..host.iter().position(|&b| b == 0).unwrap()])
            .split('.')
            .next()
            .unwrap()
            .to_string();
        let p = |s: &str| d.join(s).display().to_string();
        let conf = format!(
            "ClusterName=hyperdet-test\n\
             SlurmctldHost={host}(127.0.0.1)\n\
             SlurmctldPort={ctld_port}\n\
             SlurmdPort={d_port}\n\
             CommunicationParameters=NoInAddrAny,NoCtldInAddrAny\n\
             AuthType=auth/munge\n\
             CredType=cred/munge\n\
             AuthInfo=socket={sock}\n\
             SlurmUser=root\n\
             SlurmdUser=root\n\
             StateSaveLocation={state}\n\
             SlurmdSpoolDir={spool}\n\
             SlurmctldPidFile={cpid}\n\
             SlurmdPidFile={dpid}\n\
             SlurmctldLogFile={clog}\n\
             SlurmdLogFile={dlog}\n\
             ProctrackType=proctrack/linuxproc\n\
             TaskPlugin=task/none\n\
             JobAcctGatherType=jobacct_gather/none\n\
             AccountingStorageType=accounting_storage/none\n\
             JobCompType=jobcomp/none\n\
             SchedulerType=sched/backfill\n\
             SelectType=select/cons_tres\n\
             SelectTypeParameters=CR_Core\n\
             MpiDefault=none\n\
             SwitchType=switch/none\n\
             ReturnToService=2\n\
             MinJobAge=3600\n\
             KillWait=5\n\
             NodeName={host} NodeAddr=127.0.0.1 NodeHostname={host} CPUs=1 RealMemory=2000 State=UNKNOWN\n\
             PartitionName=test Nodes={host} Default=YES MaxTime=INFINITE State=UP\n",
            sock = sock.display(),
            state = p("state"),
            spool = p("spool"),
            cpid = p("slurmctld.pid"),
            dpid = p("slurmd.pid"),
            clog = p("log/slurmctld.log"),
            dlog = p("log/slurmd.log"),
        );
        let confp = d.join("slurm.conf");
        std::fs::write(&confp, conf).unwrap();
        let c = Cluster { dir, conf: confp };
        let st = Command::new(find("slurmctld").unwrap())
            .arg("-f")
            .arg(&c.conf)
            .arg("-c") // a clean start: no state of an earlier cluster
            .status()
            .unwrap();
        assert!(st.success(), "slurmctld did not start: {}", c.logs());
        let st = Command::new(find("slurmd").unwrap())
            .arg("-f")
            .arg(&c.conf)
            .arg("-N")
            .arg(&host)
            .status()
            .unwrap();
        assert!(st.success(), "slurmd did not start: {}", c.logs());
        let t0 = Instant::now();
        loop {
            let o = c.cmd("sinfo").args(["-h", "-o", "%t"]).output().unwrap();
            let s = String::from_utf8_lossy(&o.stdout).trim().to_string();
            if s == "idle" {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "the node is {s:?}, not idle: {}",
                c.logs()
            );
            std::thread::sleep(Duration::from_millis(300));
        }
        c
    }

    fn cmd(&self, bin: &str) -> Command {
        let mut c = Command::new(find(bin).unwrap_or_else(|| PathBuf::from(bin)));
        c.env("SLURM_CONF", &self.conf);
        c
    }

    fn logs(&self) -> String {
        let mut s = String::new();
        for f in ["slurmctld.log", "slurmd.log", "munged.log"] {
            let t =
                std::fs::read_to_string(self.dir.path().join("log").join(f)).unwrap_or_default();
            s += &format!("\n--- {f}\n{}", &t[t.len().saturating_sub(2000)..]);
        }
        s
    }

    fn hyperdet(&self) -> Command {
        let mut c = self.cmd(env!("CARGO_BIN_EXE_hyperdet"));
        c.env("RUST_LOG", "off");
        c
    }

    /// The ids of every job the controller holds.
    fn job_ids(&self) -> Vec<String> {
        let o = self
            .cmd("squeue")
            .args(["-h", "-t", "all", "-o", "%i"])
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout)
            .lines()
            .map(str::to_string)
            .collect()
    }

    fn job_state(&self, id: &str) -> String {
        let o = self
            .cmd("squeue")
            .args(["-h", "-t", "all", "-o", "%T", "-j", id])
            .output()
            .unwrap();
        String::from_utf8_lossy(&o.stdout).trim().to_string()
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        // Jobs still there (a failed assertion) are cancelled, and given time to end.
        let ids = self.job_ids();
        if !ids.is_empty() {
            let _ = self.cmd("scancel").args(&ids).status();
            let t0 = Instant::now();
            while t0.elapsed() < Duration::from_secs(30) {
                let o = self
                    .cmd("squeue")
                    .args(["-h", "-t", "RUNNING,COMPLETING", "-o", "%i"])
                    .output();
                if o.is_ok_and(|o| o.stdout.is_empty()) {
                    break;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        }
        // slurmd and slurmctld first (their jobs end with them), then munged.
        for pid in ["slurmd.pid", "slurmctld.pid", "munged.pid"] {
            let Ok(t) = std::fs::read_to_string(self.dir.path().join(pid)) else {
                continue;
            };
            let Ok(pid) = t.trim().parse::<i32>() else {
                continue;
            };
            // SAFETY: signalling a process this test started, by its pid file.
            unsafe { libc::kill(pid, libc::SIGTERM) };
            let t0 = Instant::now();
            // SAFETY: kill with signal 0 only checks that the process exists.
            while unsafe { libc::kill(pid, 0) } == 0 && t0.elapsed() < Duration::from_secs(20) {
                std::thread::sleep(Duration::from_millis(100));
            }
        }
    }
}

/// A child process killed if the test ends before it does.
struct Child(Option<std::process::Child>);

impl Child {
    fn output(mut self) -> Output {
        self.0.take().unwrap().wait_with_output().unwrap()
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn ok(o: &Output, what: &str) -> String {
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(
        o.status.success(),
        "{what} failed: {}",
        &err[err.len().saturating_sub(4000)..]
    );
    err
}

fn json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())))
        .unwrap()
}

/// The stage directory of `kind` (the experiment has one of it).
fn stage_of(work: &Path, kind: &str) -> PathBuf {
    let mut v: Vec<PathBuf> = std::fs::read_dir(work.join("stages"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| {
            // Stage directories, not their lock files beside them (`<stage>.lock`).
            p.is_dir()
                && p.file_name()
                    .unwrap()
                    .to_string_lossy()
                    .starts_with(&format!("{kind}-"))
        })
        .collect();
    assert_eq!(v.len(), 1, "{kind}: {v:?}");
    v.pop().unwrap()
}

fn submitted(err: &str) -> usize {
    let line = err
        .lines()
        .find(|l| l.starts_with("submitted "))
        .unwrap_or_else(|| panic!("no `submitted` line in {err}"));
    line["submitted ".len()..]
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

#[test]
fn an_experiment_through_slurm_gives_the_local_tables_and_resumes_a_cancelled_job() {
    if let Some(why) = why_skip() {
        eprintln!("slurm test skipped: {why}");
        return;
    }
    let t0 = Instant::now();
    let exp = repo().join("experiments/smoke_slurm.toml");
    let d = tempfile::tempdir().unwrap();
    let cluster = Cluster::up();
    eprintln!("cluster up in {:.1} s", t0.elapsed().as_secs_f64());

    // The local run, beside the cluster's jobs, at their thread count (one).
    let local = d.path().join("local");
    let local_run = Child(Some(
        cluster
            .hyperdet()
            .env("RAYON_NUM_THREADS", "1")
            .arg("reproduce")
            .arg(&exp)
            .arg("--work-dir")
            .arg(&local)
            .arg("--no-figures")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    ));

    // Two submissions at once: every stage and the tables job are submitted once.
    let work = d.path().join("slurm");
    let submit = |extra: &[&str]| {
        cluster
            .hyperdet()
            .arg("reproduce")
            .arg(&exp)
            .arg("--work-dir")
            .arg(&work)
            .arg("--executor")
            .arg("slurm")
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let (a, b) = (submit(&[]), submit(&[]));
    let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
    let (ea, eb) = (ok(&a, "first submission"), ok(&b, "second submission"));
    let stages = json(&work.join("smoke_slurm/plan.json"))["stages"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(stages, 11, "{ea}");
    let mut counts = [submitted(&ea), submitted(&eb)];
    counts.sort();
    assert_eq!(counts, [0, stages + 1], "first:\n{ea}\nsecond:\n{eb}");
    assert_eq!(cluster.job_ids().len(), stages + 1);

    // The generator's training cancelled after its first checkpoint.
    let gen_dir = stage_of(&work, "train-gen");
    let rec = json(&gen_dir.join("slurm.json"));
    let job = rec["job_id"].as_str().unwrap().to_string();
    let t = Instant::now();
    while !gen_dir.join("model/checkpoint.hdck").exists() {
        assert!(
            t.elapsed() < Duration::from_secs(300),
            "no checkpoint of train-gen: job {job} is {}; {}",
            cluster.job_state(&job),
            cluster.logs()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let st = cluster.cmd("scancel").arg(&job).status().unwrap();
    assert!(st.success());
    let t = Instant::now();
    while cluster.job_state(&job) != "CANCELLED" {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "job {job} not cancelled"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        !gen_dir.join("done.json").exists(),
        "train-gen finished before it was cancelled: the test proves nothing; give it more steps"
    );
    // The stages after it are cancelled by the scheduler (their dependency can never be met).
    let distill = stage_of(&work, "distill");
    let djob = json(&distill.join("slurm.json"))["job_id"]
        .as_str()
        .unwrap()
        .to_string();
    let t = Instant::now();
    while cluster.job_state(&djob) != "CANCELLED" {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "job {djob} not cancelled"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let dry = cluster
        .hyperdet()
        .arg("reproduce")
        .arg(&exp)
        .arg("--work-dir")
        .arg(&work)
        .arg("--executor")
        .arg("slurm")
        .arg("--dry-run")
        .output()
        .unwrap();
    let dry = ok(&dry, "dry run");
    let line = |label: &str| {
        dry.lines()
            .find(|l| l.contains(label))
            .unwrap_or_else(|| panic!("no {label} in {dry}"))
            .to_string()
    };
    let g = line("train-gen edm");
    assert!(
        g.contains(&format!("failed (job {job} CANCELLED"))
            && g.contains(&format!("slurm-{job}.log")),
        "{g}"
    );
    assert!(
        line("distill").contains("DependencyNeverSatisfied"),
        "{dry}"
    );
    assert!(line("dataset").contains(" done "), "{dry}");
    let dataset = stage_of(&work, "dataset");
    let dataset_job = json(&dataset.join("slurm.json"))["job_id"].clone();

    // The rerun resubmits what is neither done nor queued or running, resumes the generator,
    // and waits for the tables.
    let rerun = submit(&["--wait"]).wait_with_output().unwrap();
    let err = ok(&rerun, "rerun with --wait");
    let again = submitted(&err);
    // At least the generator, the student distilled from it and the tables; never a done stage.
    assert!(
        (3..=stages + 1).contains(&again),
        "{again} resubmitted: {err}"
    );
    let ds = json(&dataset.join("slurm.json"));
    assert_eq!(
        ds["job_id"], dataset_job,
        "the done dataset stage was resubmitted"
    );
    assert_eq!(ds["earlier"], serde_json::json!([]));
    assert!(err.contains("train-gen edm: "), "a progress line: {err}");
    let rec2 = json(&gen_dir.join("slurm.json"));
    let job2 = rec2["job_id"].as_str().unwrap();
    assert_ne!(job2, job);
    assert_eq!(rec2["earlier"][0].as_str(), Some(job.as_str()));
    let log = std::fs::read_to_string(gen_dir.join(format!("slurm-{job2}.log"))).unwrap();
    let step: usize = log
        .split("resuming at step ")
        .nth(1)
        .unwrap_or_else(|| panic!("the resubmitted job did not resume: {log}"))
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(step > 0, "{log}");
    assert!(
        gen_dir.join(format!("slurm-{job}.log")).exists(),
        "the first log is kept"
    );

    // The same tables as the local run.
    let lo = local_run.output();
    ok(&lo, "local run");
    let tables = |w: &Path| w.join("smoke_slurm/tables");
    let mut compared = Vec::new();
    for f in std::fs::read_dir(tables(&local)).unwrap() {
        let name = f.unwrap().file_name().to_string_lossy().into_owned();
        if name.ends_with(".json") && name != "runtime.json" {
            let a = std::fs::read(tables(&local).join(&name)).unwrap();
            let b = std::fs::read(tables(&work).join(&name)).unwrap();
            assert!(a == b, "{name} differs between the local and the Slurm run");
            compared.push(name);
        }
    }
    compared.sort();
    assert_eq!(
        compared,
        [
            "sweep-1-recovery-threshold.json",
            "table1.json",
            "table2.json",
            "table3.json"
        ],
        "{compared:?}"
    );
    assert!(work.join("smoke_slurm/figures/bev.png").exists());
    assert!(work.join("smoke_slurm/summary.txt").exists());

    // Nothing left to submit, and `hyperdet tables` shows every stage done.
    let jobs = cluster.job_ids().len();
    let last = submit(&[]).wait_with_output().unwrap();
    assert_eq!(submitted(&ok(&last, "last rerun")), 0);
    assert_eq!(cluster.job_ids().len(), jobs);
    let t = cluster
        .hyperdet()
        .arg("tables")
        .arg(work.join("smoke_slurm"))
        .output()
        .unwrap();
    let t = ok(&t, "hyperdet tables");
    assert_eq!(
        t.lines().filter(|l| l.contains("  done  ")).count(),
        stages,
        "{t}"
    );
    eprintln!("slurm test: {:.0} s", t0.elapsed().as_secs_f64());
}
