//! `quadstate up` as a supervisor, with the real binaries: a clean stop on SIGTERM, a child
//! that dies is reported and fails the run, a bad configuration stops every role with exit
//! code 2 and names the key. Each test has its own namespace.

use std::path::PathBuf;
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use quadstate_bus::Namespace;

struct Setup {
    ns: Namespace,
    dir: PathBuf,
    config: PathBuf,
}

fn setup(tag: &str) -> Setup {
    let name = format!("sup-{tag}-{}", std::process::id());
    let ns = Namespace::new(&name).unwrap();
    let dir = std::env::temp_dir().join(&name);
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("config.toml");
    std::fs::write(
        &config,
        include_str!("up_supervision.toml").replace("NAMESPACE", &name),
    )
    .unwrap();
    Setup { ns, dir, config }
}

/// Pids of processes whose command line has `argv0` first and mentions `needle`.
fn pids_of(argv0: &str, needle: &str) -> Vec<i32> {
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmdline) = std::fs::read(entry.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmdline
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).to_string())
            .collect();
        if args.first().is_some_and(|a| a == argv0) && args.iter().any(|a| a.contains(needle)) {
            pids.push(pid);
        }
    }
    pids
}

fn wait_with_timeout(child: &mut std::process::Child, limit: Duration) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            panic!("process did not exit within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// What an exited `up` printed on its (piped) stdout.
fn stdout_of(up: &mut std::process::Child) -> String {
    let mut stdout = String::new();
    std::io::Read::read_to_string(up.stdout.as_mut().unwrap(), &mut stdout).unwrap();
    stdout
}

/// The first line of `text` that starts with `prefix` ("" when none does).
fn line_of<'a>(text: &'a str, prefix: &str) -> &'a str {
    text.lines().find(|l| l.starts_with(prefix)).unwrap_or("")
}

#[test]
fn sigterm_stops_the_set_cleanly_with_exit_code_zero() {
    let s = setup("term");
    let mut up = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .arg("up")
        .arg("--config")
        .arg(&s.config)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(3));
    let roles = ["sim", "imu", "mocap", "estimator", "gait"];
    for r in roles {
        assert_eq!(
            pids_of(&format!("quadstate-{r}"), s.config.to_str().unwrap()).len(),
            1,
            "{r} not running"
        );
    }
    unsafe { libc::kill(up.id() as i32, libc::SIGTERM) };
    let status = wait_with_timeout(&mut up, Duration::from_secs(10));
    assert_eq!(status.code(), Some(0));
    // The summary says how the run ended, and prints figures a person reads.
    let stdout = stdout_of(&mut up);
    let ended = line_of(&stdout, "ended ");
    assert!(ended.ends_with("stopped by SIGTERM"), "{stdout}");
    let rate = line_of(&stdout, "estimates ");
    assert!(
        rate.split_whitespace()
            .nth(1)
            .is_some_and(|v| v.split('.').nth(1).is_some_and(|d| d.len() == 1)),
        "one decimal: {rate:?}"
    );
    for r in roles {
        assert!(
            pids_of(&format!("quadstate-{r}"), s.config.to_str().unwrap()).is_empty(),
            "{r} left running"
        );
    }
    assert!(
        quadstate_bus::shm_files(&s.ns).is_empty(),
        "{:?}",
        quadstate_bus::shm_files(&s.ns)
    );
    let _ = std::fs::remove_dir_all(&s.dir);
}

#[test]
fn a_child_that_dies_is_reported_with_its_status_and_fails_the_run() {
    let s = setup("kill");
    let mut up = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .arg("up")
        .arg("--config")
        .arg(&s.config)
        .arg("--duration")
        .arg("30")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_secs(3));
    let pids = pids_of("quadstate-mocap", s.config.to_str().unwrap());
    assert_eq!(pids.len(), 1);
    unsafe { libc::kill(pids[0], libc::SIGKILL) };
    let status = wait_with_timeout(&mut up, Duration::from_secs(15));
    assert!(!status.success());
    let mut stderr = String::new();
    std::io::Read::read_to_string(up.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(
        stderr.contains("quadstate-mocap died unexpectedly"),
        "{stderr}"
    );
    assert!(stderr.contains("signal: 9"), "{stderr}");
    let stdout = stdout_of(&mut up);
    let ended = line_of(&stdout, "ended ");
    assert!(
        ended.contains("quadstate-mocap died (signal: 9") && ended.ends_with("the set was stopped"),
        "{stdout}"
    );
    // The others were stopped, and the dead process's shared memory cleaned up.
    for r in ["sim", "imu", "estimator", "gait"] {
        assert!(
            pids_of(&format!("quadstate-{r}"), s.config.to_str().unwrap()).is_empty(),
            "{r} left running"
        );
    }
    assert!(
        quadstate_bus::shm_files(&s.ns).is_empty(),
        "{:?}",
        quadstate_bus::shm_files(&s.ns)
    );
    let _ = std::fs::remove_dir_all(&s.dir);
}

fn run_role(role: &str, config: &PathBuf) -> Output {
    Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .arg(role)
        .arg("--config")
        .arg(config)
        .output()
        .unwrap()
}

#[test]
fn a_bad_config_stops_every_role_with_exit_code_2_naming_file_and_key() {
    let s = setup("badcfg");
    let text = std::fs::read_to_string(&s.config).unwrap();
    let cases = [
        (
            text.replace("rate_hz = 480.0", "rate_hz = -480.0"),
            "mocap.rate_hz",
        ),
        (text.replace("core = 1", "core = 64"), "estimator.core"),
        (
            text.replace("wait = \"spin\"", "wait = \"nap\""),
            "estimator.wait",
        ),
        (
            text.replace("[health]", "[health]\ncolour = 1"),
            "health.colour",
        ),
        (text.replace("seed = 1", "seed = \"one\""), "scenario.seed"),
        // Non-finite and out-of-range numbers (every key has a range: crates/config RANGES).
        (
            text.replace("rate_hz = 10.0", "rate_hz = nan"),
            "health.rate_hz",
        ),
        (
            text.replace("hop_height_m = 0.38", "hop_height_m = inf"),
            "gait.controller.hop_height_m",
        ),
        (
            text.replace("torque_limit_nm = 80.0", "torque_limit_nm = 1e9"),
            "gait.controller.torque_limit_nm",
        ),
    ];
    for (i, (bad, key)) in cases.iter().enumerate() {
        assert_ne!(
            bad, &text,
            "the fixture no longer has what case {key} replaces"
        );
        let path = s.dir.join(format!("bad{i}.toml"));
        std::fs::write(&path, bad).unwrap();
        for role in ["up", "sim", "imu", "mocap", "estimator", "gait"] {
            let out = run_role(role, &path);
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert_eq!(
                out.status.code(),
                Some(2),
                "{role} with bad {key}: {stderr}"
            );
            assert!(
                stderr.contains(path.to_str().unwrap()) && stderr.contains(key),
                "{role}: {stderr}"
            );
        }
    }
    assert!(quadstate_bus::shm_files(&s.ns).is_empty());
    let _ = std::fs::remove_dir_all(&s.dir);
}

fn up(s: &Setup, extra: &[&str], summary: Option<&PathBuf>) -> std::process::Child {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quadstate"));
    c.arg("up").arg("--config").arg(&s.config).args(extra);
    if let Some(f) = summary {
        c.arg("--summary").arg(f);
    }
    c.stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn roles_running(s: &Setup) -> Vec<(String, i32)> {
    ["sim", "imu", "mocap", "estimator", "gait"]
        .iter()
        .flat_map(|r| {
            pids_of(&format!("quadstate-{r}"), s.config.to_str().unwrap())
                .into_iter()
                .map(move |p| (r.to_string(), p))
        })
        .collect()
}

#[test]
fn killing_up_with_sigkill_leaves_nothing_running_and_the_next_up_starts() {
    let s = setup("pdeath");
    let mut first = up(&s, &["--duration", "30"], None);
    let t0 = Instant::now();
    while roles_running(&s).len() < 5 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "{:?}",
            roles_running(&s)
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_secs(1));
    unsafe { libc::kill(first.id() as i32, libc::SIGKILL) };
    let _ = first.wait();
    // Every role got the parent-death signal and stopped by itself.
    let t_kill = Instant::now();
    while !roles_running(&s).is_empty() {
        assert!(
            t_kill.elapsed() < Duration::from_secs(5),
            "left running after up was killed: {:?}",
            roles_running(&s)
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    // And the next `up` in the same namespace starts and runs to the end.
    let summary = s.dir.join("second.json");
    let mut second = up(&s, &["--duration", "3"], Some(&summary));
    let status = wait_with_timeout(&mut second, Duration::from_secs(20));
    let mut stderr = String::new();
    std::io::Read::read_to_string(second.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "second up: {status:?}: {stderr}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(j["processes_alive_at_end"], 5, "{j}");
    assert_eq!(j["leftover_shm_files"], 0, "{j}");
    let _ = std::fs::remove_dir_all(&s.dir);
}

#[test]
fn a_hung_child_is_reported_from_its_silent_health_and_restarted_with_the_flag() {
    // Without --restart: reported as hung, and the run fails.
    let s = setup("hang");
    let mut plain = up(&s, &["--duration", "30", "--hang-after-ms", "500"], None);
    std::thread::sleep(Duration::from_secs(3));
    let pids = pids_of("quadstate-gait", s.config.to_str().unwrap());
    assert_eq!(pids.len(), 1);
    // Its loop stalls 2.5 s (the config's stall hook); the process stays alive.
    unsafe { libc::kill(pids[0], libc::SIGUSR1) };
    let status = wait_with_timeout(&mut plain, Duration::from_secs(15));
    let mut stderr = String::new();
    std::io::Read::read_to_string(plain.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(!status.success(), "{stderr}");
    assert!(
        stderr.contains("quadstate-gait hung: no health/gait for"),
        "{stderr}"
    );
    assert!(roles_running(&s).is_empty(), "{:?}", roles_running(&s));

    // With --restart: the hung child is killed and started again, the others untouched.
    let summary = s.dir.join("restart.json");
    let mut sup = up(
        &s,
        &["--duration", "9", "--hang-after-ms", "500", "--restart"],
        Some(&summary),
    );
    std::thread::sleep(Duration::from_secs(3));
    let before = roles_running(&s);
    let gait = pids_of("quadstate-gait", s.config.to_str().unwrap());
    assert_eq!(gait.len(), 1);
    let t_stall = Instant::now();
    unsafe { libc::kill(gait[0], libc::SIGUSR1) };
    let mut restarted = None;
    while t_stall.elapsed() < Duration::from_secs(4) {
        let now = pids_of("quadstate-gait", s.config.to_str().unwrap());
        if now.len() == 1 && now[0] != gait[0] {
            restarted = Some(t_stall.elapsed());
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let restarted = restarted.expect("the hung gait controller was not restarted");
    // Detected from 500 ms of silent health (10 Hz reports), well before the 2.5 s stall ends.
    assert!(
        restarted < Duration::from_millis(2000),
        "restarted after {restarted:?}"
    );
    let others: Vec<_> = before.iter().filter(|(r, _)| r != "gait").collect();
    let after = roles_running(&s);
    for o in &others {
        assert!(after.contains(o), "{o:?} was restarted too: {after:?}");
    }
    let status = wait_with_timeout(&mut sup, Duration::from_secs(20));
    let mut stderr = String::new();
    std::io::Read::read_to_string(sup.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "{status:?}: {stderr}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&summary).unwrap()).unwrap();
    assert_eq!(j["hangs"]["gait"], 1, "{j}");
    assert_eq!(j["restarts"]["gait"], 1, "{j}");
    assert_eq!(j["restarts"]["estimator"], 0, "{j}");
    assert_eq!(j["processes_alive_at_end"], 5, "{j}");
    let _ = std::fs::remove_dir_all(&s.dir);
}
