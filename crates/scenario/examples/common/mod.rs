//! What the consistency examples share: their arguments `[SEEDS [SECONDS [SCENARIO
//! [CONFIG]]]]` (16, 15 s, `bound-60s`, config/sim.toml), read or refused by name.

use quadstate_config::Config;
use quadstate_scenario::Scenario;

pub struct Args {
    pub seeds: u64,
    pub seconds: f64,
    pub name: String,
    pub scenario: Scenario,
    pub base: Config,
}

/// The arguments, or exit 2 with what is wrong.
pub fn args() -> Args {
    let mut args = std::env::args().skip(1);
    let refuse = |what: String| -> ! {
        eprintln!("{what}");
        std::process::exit(2)
    };
    let seeds = match args.next() {
        None => 16,
        Some(a) => match a.parse::<u64>() {
            Ok(n) if n > 0 => n,
            _ => refuse(format!("SEEDS: not a count of runs: {a:?}")),
        },
    };
    let seconds = match args.next() {
        None => 15.0,
        // An hour at most: the per-step sums are held for the whole run.
        Some(a) => match a.parse::<f64>() {
            Ok(s) if s > 0.0 && s <= 3600.0 => s,
            _ => refuse(format!("SECONDS: not a duration in (0, 3600] s: {a:?}")),
        },
    };
    let name = args.next().unwrap_or_else(|| "bound-60s".into());
    let path = args.next().map_or_else(
        || std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sim.toml"),
        std::path::PathBuf::from,
    );
    let base = Config::load(&path).unwrap_or_else(|e| refuse(e.to_string()));
    let scenario =
        Scenario::from_name(&name).unwrap_or_else(|| refuse(format!("no scenario {name:?}")));
    Args {
        seeds,
        seconds,
        name,
        scenario,
        base,
    }
}
