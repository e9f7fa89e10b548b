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
    let mut number = |default: f64, what: &str| match args.next() {
        None => (default, None),
        Some(a) => match a.parse() {
            Ok(v) => (v, None),
            Err(_) => (default, Some(format!("{what}: not a number: {a:?}"))),
        },
    };
    let (seeds, e1) = number(16.0, "SEEDS");
    let (seconds, e2) = number(15.0, "SECONDS");
    if let Some(e) = e1.or(e2) {
        refuse(e);
    }
    let name = args.next().unwrap_or_else(|| "bound-60s".into());
    let path = args.next().map_or_else(
        || std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/sim.toml"),
        std::path::PathBuf::from,
    );
    let base = Config::load(&path).unwrap_or_else(|e| refuse(e.to_string()));
    let scenario =
        Scenario::from_name(&name).unwrap_or_else(|| refuse(format!("no scenario {name:?}")));
    Args {
        seeds: seeds as u64,
        seconds,
        name,
        scenario,
        base,
    }
}
