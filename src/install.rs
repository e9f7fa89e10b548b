//! `quadstate install --prefix DIR`: puts the process set in place under a root directory, as
//! it must be on the robot. `DIR` is the root (`/` on the robot; a staging directory to check
//! or package it). The units and the robot configuration are compiled into the binary, so an
//! installed `quadstate` can install itself anywhere.
//!
//! Lays out, under DIR:
//! - `usr/local/bin/quadstate` (this executable) and `quadstate-<role>` links to it;
//! - `etc/quadstate/robot.toml` (kept if it exists, unless `--force`);
//! - `etc/systemd/system/quadstate.target` and `quadstate-<role>.service`, with the binary
//!   and configuration paths filled in as seen from the root (`/usr/local/bin`, …).
//! It does not create the `quadstate` user or enable anything: README.md says how.

use std::path::{Path, PathBuf};

const UNITS: [(&str, &str); 5] = [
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
];
const ROBOT_TOML: &str = include_str!("../config/robot.toml");
const ROLES: [&str; 5] = ["sim", "imu", "mocap", "estimator", "gait"];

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

fn install(a: &InstallArgs) -> anyhow::Result<Vec<PathBuf>> {
    use anyhow::Context;
    for (key, v) in [("--bindir", &a.bindir), ("--confdir", &a.confdir)] {
        anyhow::ensure!(
            v.starts_with('/'),
            "{key} must be an absolute path, got {v}"
        );
    }
    let mut done = Vec::new();
    let bin = under(&a.prefix, &a.bindir);
    std::fs::create_dir_all(&bin).with_context(|| format!("creating {}", bin.display()))?;
    let exe = std::env::current_exe().context("finding this executable")?;
    let target = bin.join("quadstate");
    if std::fs::canonicalize(&exe).ok() != std::fs::canonicalize(&target).ok() {
        std::fs::copy(&exe, &target)
            .with_context(|| format!("copying {} to {}", exe.display(), target.display()))?;
    }
    done.push(target);
    for role in ROLES {
        let link = bin.join(format!("quadstate-{role}"));
        let _ = std::fs::remove_file(&link);
        std::os::unix::fs::symlink("quadstate", &link)
            .with_context(|| format!("linking {}", link.display()))?;
        done.push(link);
    }
    let conf = under(&a.prefix, &a.confdir);
    std::fs::create_dir_all(&conf).with_context(|| format!("creating {}", conf.display()))?;
    let robot = conf.join("robot.toml");
    if a.force || !robot.exists() {
        std::fs::write(&robot, ROBOT_TOML)
            .with_context(|| format!("writing {}", robot.display()))?;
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
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        done.push(path);
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_unit_keeps_ipc_and_none_uses_a_dynamic_user() {
        for (name, text) in UNITS {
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
