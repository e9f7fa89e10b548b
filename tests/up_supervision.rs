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

#[test]
fn sigterm_stops_the_set_cleanly_with_exit_code_zero() {
    let s = setup("term");
    let mut up = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .arg("up")
        .arg("--config")
        .arg(&s.config)
        .stdout(Stdio::null())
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
        .stdout(Stdio::null())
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
    ];
    for (i, (bad, key)) in cases.iter().enumerate() {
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
