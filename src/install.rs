//! `quadstate install --prefix DIR`: puts the process set in place under a root directory, as
//! it must be on the robot. `DIR` is the root (`/` on the robot; a staging directory to check
//! or package it). The units and the robot configuration are compiled into the binary, so an
//! installed `quadstate` can install itself anywhere.
//!
//! Lays out, under DIR:
//! - `usr/local/bin/quadstate` (this executable without its debug info, which goes to
//!   `usr/lib/debug/usr/local/bin/quadstate.debug`, where gdb finds it through the
//!   `.gnu_debuglink` section) and `quadstate-<role>` links to it;
//! - `etc/quadstate/robot.toml` (kept if it exists, unless `--force`);
//! - `etc/systemd/system/quadstate.target` and `quadstate-<role>.service`, with the binary
//!   and configuration paths filled in as seen from the root (`/usr/local/bin`, …);
//! - `etc/sysusers.d/quadstate.conf` (the `quadstate` system user, in group `spi`),
//!   `etc/tmpfiles.d/quadstate.conf` (`/run/quadstate`, the iceoryx2 root, 0770) and
//!   `etc/udev/rules.d/60-quadstate-spi.rules` (the SPI device for group `spi`).
//!
//! Every file is written beside its destination, synced, and renamed over it: each file is
//! replaced atomically, so an install while the services run replaces the binary without
//! `text file busy` (the running processes keep the old file). The set of files is not one
//! transaction: an install that fails part way leaves some files new and names the one that
//! failed. A kept robot.toml is checked first (it must load, and keep the iceoryx2 root off
//! the units' private /tmp), so an old one stops the install before anything is replaced.
//! It enables nothing: README.md says how.

use std::path::{Path, PathBuf};

const UNITS: [(&str, &str); 8] = [
    (
        "quadstate.target",
        include_str!("../config/systemd/quadstate.target"),
    ),
    (
        "quadstate-imu.service",
        include_str!("../config/systemd/quadstate-imu.service"),
    ),
    (
        "quadstate-mocap.service",
        include_str!("../config/systemd/quadstate-mocap.service"),
    ),
    (
        "quadstate-estimator.service",
        include_str!("../config/systemd/quadstate-estimator.service"),
    ),
    (
        "quadstate-gait.service",
        include_str!("../config/systemd/quadstate-gait.service"),
    ),
    (
        "quadstate-mocap-net.service",
        include_str!("../config/systemd/quadstate-mocap-net.service"),
    ),
    (
        "quadstate-record.service",
        include_str!("../config/systemd/quadstate-record.service"),
    ),
    (
        "quadstate-bridge.service",
        include_str!("../config/systemd/quadstate-bridge.service"),
    ),
];
const ROBOT_TOML: &str = include_str!("../config/robot.toml");
const SYSUSERS: &str = "# The quadstate process set's system user (systemd-sysusers).
g spi -
u quadstate - \"quadstate process set\" - -
m quadstate spi
u quadstate-net - \"quadstate motion-capture network side (no bus)\" - -
";
const TMPFILES: &str =
    "# The iceoryx2 root of the quadstate set (bus.root_dir in robot.toml): only the set's
# group may enter it (systemd-tmpfiles --create).
d /run/quadstate 0770 quadstate quadstate -
# The relay socket of motion-capture source \"relay\": made by the receiver (quadstate),
# written by the network side (quadstate-net); new files take the directory's group.
d /run/quadstate-mocap 2770 quadstate quadstate-net -
";
const UDEV_SPI: &str =
    "# The ADIS16354's spidev (imu.spi_device in robot.toml) for group spi (the IMU reader).
SUBSYSTEM==\"spidev\", KERNEL==\"spidev0.0\", GROUP=\"spi\", MODE=\"0660\"
";
/// The roles of the multi-call binary, each a link `quadstate-<role>` to it. The bridge is
/// its own binary (installed from beside this one when it was built; otherwise a link, which
/// exits 2 naming the build command, so its unit is not restarted).
const ROLES: [&str; 6] = ["sim", "imu", "mocap", "estimator", "gait", "record"];

#[derive(clap::Args, Debug, Clone)]
pub struct InstallArgs {
    /// Root to install under (`/` on the robot).
    #[arg(long)]
    prefix: PathBuf,
    /// Binaries, as seen from the root.
    #[arg(long, default_value = "/usr/local/bin")]
    bindir: String,
    /// Configuration, as seen from the root.
    #[arg(long, default_value = "/etc/quadstate")]
    confdir: String,
    /// Overwrite an existing robot.toml.
    #[arg(long)]
    force: bool,
}

fn under(root: &Path, abs: &str) -> PathBuf {
    root.join(abs.trim_start_matches('/'))
}

pub fn run(a: &InstallArgs) -> i32 {
    match install(a) {
        Ok(paths) => {
            for p in paths {
                println!("installed {}", p.display());
            }
            0
        }
        Err(e) => {
            eprintln!("quadstate install: {e:#}");
            1
        }
    }
}

/// Writes `bytes` beside `path` and renames it over `path` (mode `mode`).
fn write_atomic(path: &Path, bytes: &[u8], mode: u32) -> anyhow::Result<()> {
    use anyhow::Context;
    use std::os::unix::fs::PermissionsExt;
    let tmp = beside(path);
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(mode))
        .with_context(|| format!("setting the mode of {}", tmp.display()))?;
    sync(&tmp)?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))
}

/// The file's data on disk before it is renamed into place (a robot loses power).
fn sync(path: &Path) -> anyhow::Result<()> {
    use anyhow::Context;
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .with_context(|| format!("syncing {}", path.display()))
}

fn beside(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map_or_else(Default::default, |n| n.to_os_string());
    let mut tmp = std::ffi::OsString::from(".");
    tmp.push(name);
    tmp.push(format!(".new-{}", std::process::id()));
    path.with_file_name(tmp)
}

/// Copies the executable beside `target`, moves its debug info to `debug` (objcopy), and
/// renames the stripped copy over `target`. Without objcopy it installs the copy as it is
/// and says so.
fn install_binary(exe: &Path, target: &Path, debug: &Path) -> anyhow::Result<Vec<PathBuf>> {
    use anyhow::Context;
    use std::os::unix::fs::PermissionsExt;
    let tmp = beside(target);
    std::fs::copy(exe, &tmp)
        .with_context(|| format!("copying {} to {}", exe.display(), tmp.display()))?;
    std::fs::set_permissions(&tmp, std::fs::Permissions::from_mode(0o755))
        .with_context(|| format!("setting the mode of {}", tmp.display()))?;
    let objcopy = |args: &[&std::ffi::OsStr]| {
        std::process::Command::new("objcopy")
            .args(args)
            .status()
            .is_ok_and(|s| s.success())
    };
    let mut done = Vec::new();
    if let Some(dir) = debug.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    // The debug link names the file as it will be found (its final name), so the debug
    // file is written in place; nothing executes it.
    let link = {
        let mut a = std::ffi::OsString::from("--add-gnu-debuglink=");
        a.push(debug);
        a
    };
    if objcopy(&[
        "--only-keep-debug".as_ref(),
        tmp.as_os_str(),
        debug.as_os_str(),
    ]) && objcopy(&["--strip-debug".as_ref(), link.as_os_str(), tmp.as_os_str()])
    {
        done.push(debug.to_path_buf());
    } else {
        eprintln!("quadstate install: objcopy failed or missing: installing with debug info");
    }
    sync(&tmp)?;
    std::fs::rename(&tmp, target)
        .with_context(|| format!("renaming {} to {}", tmp.display(), target.display()))?;
    done.insert(0, target.to_path_buf());
    Ok(done)
}

fn install(a: &InstallArgs) -> anyhow::Result<Vec<PathBuf>> {
    use anyhow::Context;
    for (key, v) in [("--bindir", &a.bindir), ("--confdir", &a.confdir)] {
        anyhow::ensure!(
            v.starts_with('/'),
            "{key} must be an absolute path, got {v}"
        );
    }
    // A kept robot.toml must suit these units before anything is replaced: they run with a
    // private /tmp, so the iceoryx2 root must be elsewhere (`bus.root_dir`), and not the
    // default either (a directory in /dev/shm any user may enter, for runs off the robot);
    // and it must pass this version's validation (e.g. `mocap.allowed_sources`).
    let robot = under(&a.prefix, &a.confdir).join("robot.toml");
    if !a.force && robot.exists() {
        let kept = quadstate_config::Config::load(&robot).with_context(|| {
            "the kept robot.toml does not suit this version (edit it, or --force to replace it)"
        })?;
        let root = &kept.bus.root_dir;
        anyhow::ensure!(
            !root.starts_with("/tmp"),
            "{}: bus.root_dir {:?} is under /tmp, which each unit has private (PrivateTmp=yes): \
             set root_dir = \"/run/quadstate\" as the shipped robot.toml does, or --force",
            robot.display(),
            root
        );
        anyhow::ensure!(
            root.as_path() != std::path::Path::new(quadstate_bus::DEFAULT_ROOT_DIR),
            "{}: bus.root_dir is the default {:?}, a directory any user may enter (for runs off \
             the robot): set root_dir = \"/run/quadstate\" as the shipped robot.toml does, or \
             --force",
            robot.display(),
            root
        );
    }
    let mut done = Vec::new();
    let bin = under(&a.prefix, &a.bindir);
    std::fs::create_dir_all(&bin).with_context(|| format!("creating {}", bin.display()))?;
    let exe = std::env::current_exe().context("finding this executable")?;
    let target = bin.join("quadstate");
    // Where gdb looks: the global debug directory, then the binary's own path.
    let debug = under(
        &a.prefix,
        &format!(
            "/usr/lib/debug{}/quadstate.debug",
            a.bindir.trim_end_matches('/')
        ),
    );
    if std::fs::canonicalize(&exe).ok() != std::fs::canonicalize(&target).ok() {
        done.extend(install_binary(&exe, &target, &debug)?);
    } else {
        done.push(target);
    }
    let bridge_built = exe.with_file_name("quadstate-bridge");
    let bridge_is_own = match (
        std::fs::canonicalize(&bridge_built),
        std::fs::canonicalize(&exe),
    ) {
        (Ok(b), Ok(me)) => b != me && b.is_file(),
        _ => false,
    };
    let mut links: Vec<&str> = ROLES.to_vec();
    let bridge_target = bin.join("quadstate-bridge");
    if bridge_is_own
        && std::fs::canonicalize(&bridge_built).ok() == std::fs::canonicalize(&bridge_target).ok()
    {
        // Installing from the installed binaries: the bridge is in place already.
        done.push(bridge_target);
    } else if bridge_is_own {
        let debug = under(
            &a.prefix,
            &format!(
                "/usr/lib/debug{}/quadstate-bridge.debug",
                a.bindir.trim_end_matches('/')
            ),
        );
        done.extend(install_binary(&bridge_built, &bridge_target, &debug)?);
    } else {
        println!(
            "the Zenoh bridge was not built (cargo build --release -p quadstate-proc-bridge): \
             quadstate-bridge is a link that says so"
        );
        links.push("bridge");
    }
    for role in links {
        let link = bin.join(format!("quadstate-{role}"));
        let tmp = beside(&link);
        let _ = std::fs::remove_file(&tmp);
        std::os::unix::fs::symlink("quadstate", &tmp)
            .with_context(|| format!("linking {}", tmp.display()))?;
        std::fs::rename(&tmp, &link).with_context(|| format!("renaming to {}", link.display()))?;
        done.push(link);
    }
    let conf = under(&a.prefix, &a.confdir);
    std::fs::create_dir_all(&conf).with_context(|| format!("creating {}", conf.display()))?;
    let robot = conf.join("robot.toml");
    if a.force || !robot.exists() {
        write_atomic(&robot, ROBOT_TOML.as_bytes(), 0o644)?;
        done.push(robot);
    } else {
        println!("kept {} (use --force to overwrite)", robot.display());
    }
    let units = under(&a.prefix, "/etc/systemd/system");
    std::fs::create_dir_all(&units).with_context(|| format!("creating {}", units.display()))?;
    for (name, text) in UNITS {
        let path = units.join(name);
        let text = text
            .replace("@BINDIR@", a.bindir.trim_end_matches('/'))
            .replace("@CONFDIR@", a.confdir.trim_end_matches('/'));
        write_atomic(&path, text.as_bytes(), 0o644)?;
        done.push(path);
    }
    for (dir, name, text) in [
        ("/etc/sysusers.d", "quadstate.conf", SYSUSERS),
        ("/etc/tmpfiles.d", "quadstate.conf", TMPFILES),
        ("/etc/udev/rules.d", "60-quadstate-spi.rules", UDEV_SPI),
    ] {
        let dir = under(&a.prefix, dir);
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join(name);
        write_atomic(&path, text.as_bytes(), 0o644)?;
        done.push(path);
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_are_replaced_by_rename_so_a_running_binary_is_never_written_over() {
        let dir = std::env::temp_dir().join(format!("qs-install-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let target = dir.join("f");
        std::fs::write(&target, b"old").unwrap();
        // A reader holding the old file (as a running process holds its executable).
        let held = std::fs::File::open(&target).unwrap();
        write_atomic(&target, b"new", 0o644).unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"new");
        let mut old = String::new();
        std::io::Read::read_to_string(&mut &held, &mut old).unwrap();
        assert_eq!(old, "old", "the open file was changed in place");
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().flatten().collect();
        assert_eq!(left.len(), 1, "a temporary file was left: {left:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn every_unit_keeps_ipc_and_none_uses_a_dynamic_user() {
        for (name, text) in UNITS {
            if name == "quadstate-mocap-net.service" {
                // Not a role of the bus: no notify protocol, and no shared memory to keep.
                assert!(
                    text.lines().any(|l| l.trim() == "User=quadstate-net"),
                    "{name}"
                );
                assert!(!text.contains("/dev/shm"), "{name}");
                assert!(text
                    .lines()
                    .any(|l| l.trim() == "RestartPreventExitStatus=2"));
                continue;
            }
            if name.ends_with(".service") {
                assert!(text.lines().any(|l| l.trim() == "RemoveIPC=no"), "{name}");
                assert!(text.lines().any(|l| l.trim() == "Type=notify"), "{name}");
                assert!(
                    text.lines().any(|l| l.trim() == "PartOf=quadstate.target"),
                    "{name}"
                );
                assert!(
                    text.lines().any(|l| l.trim().starts_with("WatchdogSec=")),
                    "{name}"
                );
                assert!(
                    text.lines().any(|l| l.trim() == "Restart=on-failure"),
                    "{name}"
                );
            }
            assert!(
                !text
                    .lines()
                    .any(|l| l.trim_start().starts_with("DynamicUser")),
                "{name}"
            );
            assert!(
                !text.lines().any(|l| l.trim_start().starts_with("BindsTo=")),
                "{name}"
            );
        }
    }
}
