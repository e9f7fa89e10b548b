//! `quadstate bench [--quick] [--json FILE] [--out DIR] [--config FILE] [--only PARTS]`:
//! bus-hop baselines, the estimator's cycle by part, and the real process set end to end, in
//! one run; prints the table, writes `.hgrm` files and PNG plots to `--out`, the figures as
//! JSON to `--json`.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use quadstate_bench::e2e::{self, E2eConfig};
use quadstate_bench::hop::{self, HopConfig, Placement, Transport, Wake};
use quadstate_bench::{
    cycle, plot_distributions, table_header, table_row, write_hgrm_files, Figure,
};
use quadstate_bus::Namespace;

#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Fewer samples (under 20 s in all).
    #[arg(long)]
    quick: bool,
    /// Write every figure as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Directory for the `.hgrm` files and the plots.
    #[arg(long, default_value = "target/bench")]
    out: PathBuf,
    /// Process-set configuration of the end-to-end runs.
    #[arg(long, default_value = "config/sim.toml")]
    config: PathBuf,
    /// Comma-separated subset of: hop, cycle, e2e.
    #[arg(long, default_value = "hop,cycle,e2e")]
    only: String,
}

struct Sizes {
    busy_round_trips: u64,
    event_round_trips: u64,
    warmup: u64,
    cycle_calls: u64,
    e2e_warmup: Duration,
    e2e_measure: Duration,
}

fn machine() -> serde_json::Value {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_default();
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
        .map(|s| s.trim().to_string())
        .unwrap_or_default();
    serde_json::json!({
        "cpu": cpu,
        "cores": quadstate_rt::available_cores(),
        "kernel": kernel,
    })
}

fn ratio(a: &Figure, b: &Figure) -> f64 {
    let d = b.quantile(0.5);
    if d == 0 {
        f64::NAN
    } else {
        a.quantile(0.5) as f64 / d as f64
    }
}

pub fn run(args: &BenchArgs) -> i32 {
    match run_inner(args) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("quadstate bench: {e:#}");
            1
        }
    }
}

fn run_inner(args: &BenchArgs) -> anyhow::Result<()> {
    quadstate_bus::quiet_iceoryx2_logs();
    let started = Instant::now();
    let parts: Vec<&str> = args.only.split(',').map(str::trim).collect();
    for p in &parts {
        if !["hop", "cycle", "e2e"].contains(p) {
            anyhow::bail!("--only: unknown part `{p}` (hop, cycle, e2e)");
        }
    }
    let sizes = if args.quick {
        Sizes {
            busy_round_trips: 5_000,
            event_round_trips: 1_500,
            warmup: 200,
            cycle_calls: 3_000,
            e2e_warmup: Duration::from_millis(300),
            e2e_measure: Duration::from_millis(1500),
        }
    } else {
        Sizes {
            busy_round_trips: 50_000,
            event_round_trips: 10_000,
            warmup: 2_000,
            cycle_calls: 20_000,
            e2e_warmup: Duration::from_secs(1),
            e2e_measure: Duration::from_secs(12),
        }
    };
    std::fs::create_dir_all(&args.out)?;
    let cores = quadstate_rt::available_cores();
    let first = cores.first().copied().unwrap_or(0);
    let second = cores.get(1).copied().unwrap_or(first);
    let pid = std::process::id();
    let ns = Namespace::new(&format!("bench-{pid}"))?;
    let mut figures: Vec<Figure> = Vec::new();
    let mut hop_keys: Vec<(&str, usize)> = Vec::new();

    if parts.contains(&"hop") {
        let mut placements = vec![Placement {
            pinger_core: first,
            ponger_core: first,
        }];
        if second != first {
            placements.insert(
                0,
                Placement {
                    pinger_core: first,
                    ponger_core: second,
                },
            );
        }
        for placement in &placements {
            for wake in [Wake::BusyPoll, Wake::Event] {
                for transport in Transport::ALL {
                    let config = HopConfig {
                        transport,
                        wake,
                        placement: *placement,
                        round_trips: match wake {
                            Wake::BusyPoll => sizes.busy_round_trips,
                            Wake::Event => sizes.event_round_trips,
                        },
                        warmup: sizes.warmup,
                    };
                    let r = hop::run(config, &ns);
                    let _ = quadstate_bus::remove_namespace_leftovers(&ns);
                    let r = r.map_err(|e| anyhow::anyhow!("hop {}: {e}", config.name()))?;
                    let what = format!(
                        "{} {} pinger core {} ponger core {}",
                        transport.name(),
                        wake.name(),
                        placement.pinger_core,
                        placement.ponger_core
                    );
                    if wake == Wake::BusyPoll && !placement.same_core() {
                        let key = match transport {
                            Transport::Ours => "hop_ns",
                            Transport::RawIceoryx2 => "raw_iceoryx2_hop_ns",
                            Transport::Udp => "udp_hop_ns",
                            Transport::Uds => "uds_hop_ns",
                        };
                        hop_keys.push((key, figures.len()));
                    }
                    figures.push(Figure::new(
                        format!("hop_{}", config.name()),
                        format!("round trip / 2, {what}"),
                        r.half_round_trip_ns,
                    ));
                    figures.push(Figure::new(
                        format!("oneway_{}", config.name()),
                        format!("receive − header sent_ns, {what}"),
                        r.one_way_ns,
                    ));
                    eprintln!("bench: {} done", config.name());
                }
            }
        }
    }

    if parts.contains(&"cycle") {
        let parts = cycle::run(sizes.cycle_calls, &ns);
        let _ = quadstate_bus::remove_namespace_leftovers(&ns);
        for p in parts? {
            figures.push(Figure::new(
                format!("cycle_{}", p.name),
                format!("estimator {} (one call, incl. one clock read)", p.name),
                p.ns,
            ));
        }
        eprintln!("bench: estimator cycle parts done");
    }

    let mut e2e_keys: Vec<(&str, usize)> = Vec::new();
    let mut up_summaries = serde_json::Map::new();
    if parts.contains(&"e2e") {
        let exe = std::env::current_exe()?;
        let config =
            quadstate_config::Config::load(&args.config).map_err(|e| anyhow::anyhow!("{e}"))?;
        let estimator_core = config.estimator.core;
        let other = cores
            .iter()
            .copied()
            .find(|c| *c != estimator_core)
            .unwrap_or(estimator_core);
        for (i, (wait, hog)) in [
            ("spin", false),
            ("spin", true),
            ("event", false),
            ("event", true),
        ]
        .into_iter()
        .enumerate()
        {
            let label = format!("{wait}_{}", if hog { "hog" } else { "idle" });
            let c = E2eConfig {
                exe: exe.clone(),
                base_config: args.config.clone(),
                work_dir: args.out.clone(),
                namespace: format!("bench-e2e-{pid}-{i}"),
                wait,
                hog_core: hog.then_some(other),
                probe_core: other,
                warmup: sizes.e2e_warmup,
                measure: sizes.e2e_measure,
            };
            let r = e2e::run(&c).map_err(|e| anyhow::anyhow!("e2e {label}: {e}"))?;
            let place = format!(
                "estimator core {estimator_core}, probe core {other}{}",
                if hog {
                    format!(", CPU hog on core {other}")
                } else {
                    String::new()
                }
            );
            if label == "spin_idle" {
                e2e_keys.push(("e2e_ns", figures.len()));
                e2e_keys.push(("e2e_from_reader_ns", figures.len() + 1));
                e2e_keys.push(("e2e_reader_to_published_ns", figures.len() + 2));
                e2e_keys.push(("estimate_age_at_use_ns", figures.len() + 3));
            }
            figures.push(Figure::new(
                format!("e2e_stamp_{label}"),
                format!("IMU stamp_ns → estimate received by the probe, {wait}, {place}"),
                r.stamp_to_received_ns,
            ));
            figures.push(Figure::new(
                format!("e2e_reader_{label}"),
                format!("IMU reader sent_ns → estimate received by the probe, {wait}, {place}"),
                r.reader_to_received_ns,
            ));
            figures.push(Figure::new(
                format!("e2e_published_{label}"),
                format!("IMU reader sent_ns → estimator sent_ns (no probe), {wait}, {place}"),
                r.reader_to_published_ns,
            ));
            figures.push(Figure::new(
                format!("age_at_use_{label}"),
                format!("gait command sent_ns − sent_ns of the estimate it used, {wait}, {place}"),
                r.age_at_use_ns,
            ));
            figures.push(Figure::new(
                format!("stamp_to_command_{label}"),
                format!(
                    "gait command sent_ns − IMU stamp of the estimate it used, {wait}, {place}"
                ),
                r.stamp_to_command_ns,
            ));
            if let Some(s) = r.up_summary {
                up_summaries.insert(label.clone(), s);
            }
            eprintln!("bench: e2e {label} done ({} estimates)", r.estimates_seen);
        }
    }

    // Table, files, plots.
    println!("{}", table_header());
    for f in &figures {
        println!("{}", table_row(f));
    }
    let by_key = |key: &str| {
        hop_keys
            .iter()
            .chain(&e2e_keys)
            .find(|(k, _)| *k == key)
            .map(|(_, i)| &figures[*i])
    };
    let mut ratios = serde_json::Map::new();
    if let (Some(ours), Some(raw), Some(udp), Some(uds)) = (
        by_key("hop_ns"),
        by_key("raw_iceoryx2_hop_ns"),
        by_key("udp_hop_ns"),
        by_key("uds_hop_ns"),
    ) {
        let r = [
            ("ours_over_raw_iceoryx2_p50", ratio(ours, raw)),
            ("udp_over_ours_p50", ratio(udp, ours)),
            ("uds_over_ours_p50", ratio(uds, ours)),
        ];
        println!();
        for (k, v) in r {
            println!("{k:<44} {v:>9.2}");
            ratios.insert(k.into(), serde_json::json!(v));
        }
    }
    let hgrm_dir = args.out.join("hgrm");
    write_hgrm_files(&hgrm_dir, &figures)?;
    let mut plots = Vec::new();
    let mut plot = |file: &str, title: &str, pick: &dyn Fn(&Figure) -> bool| {
        let chosen: Vec<&Figure> = figures.iter().filter(|f| pick(f)).collect();
        if chosen.is_empty() {
            return;
        }
        let path = args.out.join(file);
        match plot_distributions(&path, title, &chosen) {
            Ok(()) => plots.push(path),
            Err(e) => eprintln!("quadstate bench: warning: {e}"),
        }
    };
    plot(
        "hop_busy.png",
        "One hop, busy-poll (round trip / 2)",
        &|f| f.name.starts_with("hop_") && f.name.contains("_busy_"),
    );
    plot(
        "hop_event.png",
        "One hop, event wake-up (round trip / 2)",
        &|f| f.name.starts_with("hop_") && f.name.contains("_event_"),
    );
    plot("cycle.png", "Estimator cycle by part", &|f| {
        f.name.starts_with("cycle_")
    });
    plot("e2e.png", "End to end, real process set", &|f| {
        f.name.starts_with("e2e_")
            || f.name.starts_with("age_at_use_")
            || f.name.starts_with("stamp_to_command_")
    });
    let elapsed = started.elapsed().as_secs_f64();
    println!(
        "\nhistograms: {}  plots: {}  ({elapsed:.1} s)",
        hgrm_dir.display(),
        plots
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    if let Some(path) = &args.json {
        let mut j = serde_json::Map::new();
        for (k, i) in hop_keys.iter().chain(&e2e_keys) {
            j.insert((*k).into(), figures[*i].json());
        }
        let all: serde_json::Map<String, serde_json::Value> =
            figures.iter().map(|f| (f.name.clone(), f.json())).collect();
        j.insert("figures".into(), serde_json::Value::Object(all));
        j.insert("ratios".into(), serde_json::Value::Object(ratios));
        j.insert("machine".into(), machine());
        j.insert("quick".into(), serde_json::json!(args.quick));
        j.insert("duration_s".into(), serde_json::json!(elapsed));
        j.insert(
            "up_summaries".into(),
            serde_json::Value::Object(up_summaries),
        );
        write_json(path, &serde_json::Value::Object(j))?;
    }
    Ok(())
}

fn write_json(path: &Path, v: &serde_json::Value) -> anyhow::Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(v)?)
        .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
}
