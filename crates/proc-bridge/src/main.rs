//! `quadstate-bridge --config F`: the Zenoh bridge as a binary of its own, so that the roles
//! of the set (the multi-call `quadstate`) never carry Zenoh: `cargo run --release` builds no
//! Zenoh, and a role's start-up is not slowed by it. `quadstate up --bridge`,
//! `quadstate bridge` and `quadstate-bridge.service` all run this binary; `up` finds it
//! beside its own executable.
//!
//! Exit codes are the roles' (`quadstate_rt::exit_code`): 2 a bad config or command line, 3
//! the bus or the Zenoh session could not be opened.

use std::path::PathBuf;
use std::process::ExitCode;

use quadstate_messages::Role;
use quadstate_rt::{exit_code, Shutdown};

const USAGE: &str = "usage: quadstate-bridge [--config FILE]   (default config/sim.toml)";

/// The configuration file of `--config F` (or `--config=F`).
fn config_arg(args: &[String]) -> Result<PathBuf, String> {
    let mut config = PathBuf::from("config/sim.toml");
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if a == "--config" {
            config = it
                .next()
                .map(PathBuf::from)
                .ok_or_else(|| "--config needs a file".to_string())?;
        } else if let Some(v) = a.strip_prefix("--config=") {
            config = PathBuf::from(v);
        } else {
            return Err(format!("unexpected argument {a:?}"));
        }
    }
    Ok(config)
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "--help" || a == "-h") {
        println!("{USAGE}");
        return ExitCode::SUCCESS;
    }
    let path = match config_arg(&args) {
        Ok(p) => p,
        Err(e) => {
            eprintln!("quadstate-bridge: {e}\n{USAGE}");
            return ExitCode::from(exit_code::CONFIG as u8);
        }
    };
    ExitCode::from(run(&path) as u8)
}

fn run(path: &std::path::Path) -> i32 {
    let role = Role::Bridge;
    quadstate_rt::set_process_name(&format!("qs-{}", role.name()));
    quadstate_bus::quiet_iceoryx2_logs();
    let config = match quadstate_config::Config::load(path) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate-bridge: {e}");
            return exit_code::CONFIG;
        }
    };
    if config.estimator.exclusive_core {
        // Keep off the estimator's core; with a single core there is nowhere else to go.
        let _ = quadstate_rt::avoid_core(config.estimator.core);
    }
    let shutdown = match Shutdown::install() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("quadstate-bridge: cannot install signal handlers: {e}");
            return exit_code::BUS;
        }
    };
    let avoid = config
        .estimator
        .exclusive_core
        .then_some(config.estimator.core);
    // READY / WATCHDOG / STOPPING for systemd (a no-op when not started by it).
    let link = quadstate_rt::systemd::SystemdLink::from_env_avoiding(avoid);
    // The dead nodes no consumer sweeps, once the bridge is up (as every role does); a bad
    // namespace is the role's to report.
    let _sweep = config.bus.namespace().ok().and_then(|ns| {
        quadstate_rt::sweeper::SweepAfterStart::for_process(ns, avoid, "quadstate-bridge")
    });
    match quadstate_proc_bridge::run(&config, &shutdown, &link) {
        Ok(()) => exit_code::OK,
        Err(e) => {
            eprintln!("quadstate-bridge: {e}");
            e.code
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_config_argument_is_read_in_both_spellings_and_anything_else_is_refused() {
        let s = |v: &[&str]| v.iter().map(|a| a.to_string()).collect::<Vec<_>>();
        assert_eq!(
            config_arg(&s(&["--config", "a.toml"])),
            Ok(PathBuf::from("a.toml"))
        );
        assert_eq!(
            config_arg(&s(&["--config=b.toml"])),
            Ok(PathBuf::from("b.toml"))
        );
        assert_eq!(config_arg(&[]), Ok(PathBuf::from("config/sim.toml")));
        assert!(config_arg(&s(&["--config"])).is_err());
        assert!(config_arg(&s(&["--confg", "x"]))
            .unwrap_err()
            .contains("--confg"));
    }
}
