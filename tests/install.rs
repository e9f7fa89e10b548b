//! `quadstate install` into a staging root, as on the robot: the binary goes in without its
//! debug info (kept beside, where gdb finds it), every file is replaced by rename (an install
//! while the installed binary runs succeeds and leaves the running process alone), and the
//! system user, the iceoryx2 root and the SPI device rule come with it.

use std::path::Path;
use std::process::{Command, Stdio};

fn install(root: &Path) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .args(["install", "--prefix"])
        .arg(root)
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{text}");
    text
}

fn sections(bin: &Path) -> String {
    let out = Command::new("readelf").arg("-S").arg(bin).output().unwrap();
    assert!(out.status.success());
    String::from_utf8_lossy(&out.stdout).to_string()
}

#[test]
fn an_install_is_stripped_atomic_while_running_and_brings_its_user_runtime_dir_and_device_rule() {
    let root = std::env::temp_dir().join(format!("qs-install-e2e-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    install(&root);
    let bin = root.join("usr/local/bin/quadstate");
    let debug = root.join("usr/lib/debug/usr/local/bin/quadstate.debug");
    let built = sections(Path::new(env!("CARGO_BIN_EXE_quadstate")));
    assert!(
        built.contains(".debug_info"),
        "the test binary has no debug info to strip"
    );
    let installed = sections(&bin);
    assert!(
        !installed.contains(".debug_info"),
        "installed with debug info"
    );
    assert!(installed.contains(".gnu_debuglink"), "no debug link");
    assert!(
        sections(&debug).contains(".debug_info"),
        "the debug file has no debug info"
    );
    let (b, d) = (
        std::fs::metadata(&bin).unwrap().len(),
        std::fs::metadata(Path::new(env!("CARGO_BIN_EXE_quadstate")))
            .unwrap()
            .len(),
    );
    eprintln!(
        "installed binary {:.1} MB (built {:.1} MB)",
        b as f64 / 1e6,
        d as f64 / 1e6
    );
    // The installed binary runs (a role link too), and an install while it runs succeeds.
    let mut running = Command::new(&bin)
        .args([
            "mocap-send",
            "--to",
            "127.0.0.1:9",
            "--duration",
            "5",
            "--config",
        ])
        .arg(root.join("etc/quadstate/robot.toml"))
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(300));
    let again = install(&root);
    assert!(
        again.contains("kept"),
        "robot.toml was overwritten: {again}"
    );
    assert!(
        running.try_wait().unwrap().is_none(),
        "the running binary was disturbed"
    );
    let _ = running.kill();
    let _ = running.wait();
    let help = Command::new(root.join("usr/local/bin/quadstate-estimator"))
        .arg("--help")
        .output()
        .unwrap();
    assert!(help.status.success());
    for (path, needle) in [
        ("etc/sysusers.d/quadstate.conf", "u quadstate"),
        (
            "etc/tmpfiles.d/quadstate.conf",
            "d /run/quadstate 0770 quadstate quadstate",
        ),
        ("etc/udev/rules.d/60-quadstate-spi.rules", "GROUP=\"spi\""),
        (
            "etc/systemd/system/quadstate-imu.service",
            "DeviceAllow=/dev/spidev0.0 rw",
        ),
    ] {
        let text = std::fs::read_to_string(root.join(path)).unwrap();
        assert!(text.contains(needle), "{path}: no {needle:?}");
    }
    // robot.toml's iceoryx2 root is the directory tmpfiles.d makes and the units may write.
    let robot = std::fs::read_to_string(root.join("etc/quadstate/robot.toml")).unwrap();
    assert!(robot.contains("root_dir = \"/run/quadstate\""));
    for role in ["imu", "mocap", "estimator", "gait"] {
        let unit = std::fs::read_to_string(
            root.join(format!("etc/systemd/system/quadstate-{role}.service")),
        )
        .unwrap();
        assert!(
            unit.lines().any(|l| l.starts_with("ReadWritePaths=")
                && l.contains("/run/quadstate")
                && l.contains("/dev/shm")),
            "{role}"
        );
        assert!(
            unit.lines().any(|l| l == "RestartPreventExitStatus=2"),
            "{role}"
        );
    }
    // Nothing temporary left behind.
    let leftovers: Vec<_> = walk(&root)
        .into_iter()
        .filter(|p| p.to_string_lossy().contains(".new-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    std::fs::remove_dir_all(&root).unwrap();
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() && !p.is_symlink() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[test]
fn a_kept_robot_toml_that_does_not_suit_the_units_stops_the_install_before_anything_is_replaced() {
    let root = std::env::temp_dir().join(format!("qs-install-old-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let conf = root.join("etc/quadstate");
    std::fs::create_dir_all(&conf).unwrap();
    // A robot.toml of an older version: no bus.root_dir, so its root would be the default
    // (/dev/shm/quadstate, any user may enter), or one under /tmp, which every unit has
    // private.
    let shipped = include_str!("../config/robot.toml");
    let under_tmp = shipped.replace(
        "root_dir = \"/run/quadstate\"",
        "root_dir = \"/tmp/iceoryx2/quadstate\"",
    );
    assert_ne!(under_tmp, shipped);
    for (kept, why) in [
        (&under_tmp, "PrivateTmp"),
        (
            &shipped.replace("root_dir = \"/run/quadstate\"\n", ""),
            "/dev/shm/quadstate",
        ),
    ] {
        std::fs::write(conf.join("robot.toml"), kept).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_quadstate"))
            .args(["install", "--prefix"])
            .arg(&root)
            .output()
            .unwrap();
        let said = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{said}");
        assert!(
            said.contains("bus.root_dir") && said.contains(why),
            "{said}"
        );
    }
    let old = shipped.replace("root_dir = \"/run/quadstate\"\n", "");
    assert_ne!(old, shipped);
    assert!(
        !root.join("usr/local/bin/quadstate").exists(),
        "the binary was installed"
    );
    assert_eq!(
        std::fs::read_to_string(conf.join("robot.toml")).unwrap(),
        old
    );
    std::fs::remove_dir_all(&root).unwrap();
}
