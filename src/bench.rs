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
    /// Print the README's markdown table from a JSON this command wrote, and exit (nothing is
    /// measured): the table comes from one run, never from several.
    #[arg(long)]
    table_from: Option<PathBuf>,
    /// Comma-separated subset of: floor, hop, cycle, e2e, record (the set with and without
    /// the recorder, in interleaved rounds).
    #[arg(long, default_value = "floor,hop,cycle,e2e,record")]
    only: String,
    /// Rounds of the recorder comparison (each runs the set without and with it); default 4,
    /// 2 with --quick.
    #[arg(long)]
    record_rounds: Option<u32>,
}

struct Sizes {
    /// Each floor variant's share of one round, and the rounds.
    floor_slice: Duration,
    floor_rounds: u32,
    /// Round trips of each variant in one round of the interleaved hop comparison.
    ratio_round_trips: u64,
    ratio_rounds: u32,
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

/// The markdown table of one run's JSON: every figure, in the run's order, in µs.
fn table_from(path: &Path) -> anyhow::Result<()> {
    let text =
        std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let j: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let figures = j["figures"]
        .as_object()
        .ok_or_else(|| anyhow::anyhow!("{}: no `figures` object", path.display()))?;
    let order = j["figure_order"].as_array();
    let names: Vec<String> = match order {
        Some(o) => o
            .iter()
            .filter_map(|v| v.as_str().map(String::from))
            .collect(),
        None => figures.keys().cloned().collect(),
    };
    println!("| figure | what | p50 µs | p90 | p99 | p99.9 | max | count |");
    println!("|---|---|---|---|---|---|---|---|");
    let us = |v: &serde_json::Value| v.as_f64().map_or("–".into(), |x| format!("{:.2}", x / 1e3));
    for name in names {
        let f = &figures[&name];
        println!(
            "| `{name}` | {} | {} | {} | {} | {} | {} | {} |",
            f["what"].as_str().unwrap_or(""),
            us(&f["p50"]),
            us(&f["p90"]),
            us(&f["p99"]),
            us(&f["p999"]),
            us(&f["max"]),
            f["count"]
        );
    }
    if let Some(r) = j["ratios"].as_object() {
        let parts: Vec<String> = r
            .iter()
            .map(|(k, v)| format!("{k} = {:.2}", v.as_f64().unwrap_or(f64::NAN)))
            .collect();
        println!("\nRatios of one window each: {}.", parts.join(", "));
    }
    let h = &j["hop_ratio_rounds"];
    if let Some(m) = h["median"].as_f64() {
        println!(
            "Ours / raw iceoryx2 over {} interleaved rounds: median {m:.2}, min {:.2}, max {:.2}.",
            h["per_round"].as_array().map_or(0, |a| a.len()),
            h["min"].as_f64().unwrap_or(f64::NAN),
            h["max"].as_f64().unwrap_or(f64::NAN)
        );
    }
    println!(
        "Whole run: {:.0} s{}.",
        j["duration_s"].as_f64().unwrap_or(f64::NAN),
        if j["quick"].as_bool() == Some(true) {
            ", --quick"
        } else {
            ""
        }
    );
    Ok(())
}

pub fn run(args: &BenchArgs) -> i32 {
    if let Some(path) = &args.table_from {
        return match table_from(path) {
            Ok(()) => 0,
            Err(e) => {
                eprintln!("quadstate bench: {e:#}");
                2
            }
        };
    }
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
        if *p == "bridge" {
            anyhow::bail!(
                "--only bridge: the bridge's benchmark is `cargo bench --bench bridge` (it needs \
                 a Zenoh session, which this binary does not link)"
            );
        }
        if !["floor", "hop", "cycle", "e2e", "record"].contains(p) {
            anyhow::bail!("--only: unknown part `{p}` (floor, hop, cycle, e2e, record)");
        }
    }
    let sizes = if args.quick {
        Sizes {
            floor_slice: Duration::from_millis(150),
            floor_rounds: 2,
            ratio_round_trips: 1_000,
            ratio_rounds: 4,
            busy_round_trips: 5_000,
            event_round_trips: 1_500,
            warmup: 200,
            cycle_calls: 3_000,
            e2e_warmup: Duration::from_millis(300),
            e2e_measure: Duration::from_millis(1500),
        }
    } else {
        Sizes {
            floor_slice: Duration::from_secs(1),
            floor_rounds: 3,
            ratio_round_trips: 5_000,
            ratio_rounds: 10,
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
    // Per-core floors: JSON key → [(core name, figure index)].
    let mut floor_keys: Vec<(&str, Vec<(String, usize)>)> = Vec::new();
    let mut hop_ratio_rounds = serde_json::Value::Null;
    let run_config =
        quadstate_config::Config::load(&args.config).map_err(|e| anyhow::anyhow!("{e}"))?;

    if parts.contains(&"floor") {
        use quadstate_bench::floor::{self, Sched};
        let hop = floor::atomic_hop((first, second), sizes.busy_round_trips, sizes.warmup)?;
        hop_keys.push(("atomic_floor_hop_ns", figures.len()));
        figures.push(Figure::new(
            "floor_atomic_hop",
            format!("bare shared-memory atomic ping-pong / 2, cores {first}↔{second}"),
            hop,
        ));
        // The schedulings the processes use: the timer-driven ones at the IMU reader's FIFO
        // priority, the estimator's loop at its own (normal when 0).
        let sched = |p: i32| if p > 0 { Sched::Fifo(p) } else { Sched::Normal };
        let timer_sched = sched(
            run_config
                .realtime
                .imu_fifo_priority
                .max(run_config.realtime.gait_fifo_priority),
        );
        let est_core = run_config.estimator.core;
        let est_sched = sched(run_config.estimator.fifo_priority);
        let mut stall_variants: Vec<(usize, Sched)> =
            cores.iter().map(|c| (*c, Sched::Normal)).collect();
        if est_sched != Sched::Normal {
            stall_variants.push((est_core, est_sched));
        }
        // Fifo 80 on the estimator's core as well, the robot's own setting, for the choice of
        // its wait mode.
        if !stall_variants.contains(&(est_core, Sched::Fifo(80))) && cores.contains(&est_core) {
            stall_variants.push((est_core, Sched::Fifo(80)));
        }
        let mut timer_variants: Vec<(usize, Sched)> =
            cores.iter().map(|c| (*c, timer_sched)).collect();
        if timer_sched != Sched::Normal {
            timer_variants.extend(cores.iter().map(|c| (*c, Sched::Normal)));
        }
        let mut stall_h: Vec<hdrhistogram::Histogram<u64>> = stall_variants
            .iter()
            .map(|_| quadstate_rt::monitor::new_histogram())
            .collect();
        let mut timer_h: Vec<hdrhistogram::Histogram<u64>> = timer_variants
            .iter()
            .map(|_| quadstate_rt::monitor::new_histogram())
            .collect();
        // Rounds: every variant once per round (A B C … A B C …), so a drift of the machine
        // over the run reaches every variant alike.
        for _ in 0..sizes.floor_rounds {
            for (i, (core, sc)) in stall_variants.iter().enumerate() {
                stall_h[i].add(floor::stall(*core, *sc, sizes.floor_slice)?)?;
            }
            for (i, (core, sc)) in timer_variants.iter().enumerate() {
                timer_h[i].add(floor::timer(*core, *sc, sizes.floor_slice)?)?;
            }
        }
        let mut stall_keys = Vec::new();
        let mut stall_fifo_keys = Vec::new();
        for ((core, sc), h) in stall_variants.iter().zip(stall_h) {
            let entry = (format!("core{core}"), figures.len());
            if *sc == Sched::Normal {
                stall_keys.push(entry);
            } else {
                stall_fifo_keys.push((format!("core{core}_{}", sc.name()), figures.len()));
            }
            figures.push(Figure::new(
                format!("floor_stall_core{core}_{}", sc.name()),
                format!(
                    "busy loop on core {core} at {}: longest gap in each 1 ms",
                    sc.name()
                ),
                h,
            ));
        }
        let mut timer_keys = Vec::new();
        let mut timer_normal_keys = Vec::new();
        for ((core, sc), h) in timer_variants.iter().zip(timer_h) {
            let entry = (format!("core{core}"), figures.len());
            if *sc == timer_sched {
                timer_keys.push(entry);
            } else {
                timer_normal_keys.push(entry);
            }
            figures.push(Figure::new(
                format!("floor_timer_core{core}_{}", sc.name()),
                format!(
                    "1 kHz absolute timer on core {core} at {}: wake-up lateness",
                    sc.name()
                ),
                h,
            ));
        }
        floor_keys.push(("stall_floor_ns", stall_keys));
        floor_keys.push(("stall_floor_fifo_ns", stall_fifo_keys));
        floor_keys.push(("timer_floor_ns", timer_keys));
        if !timer_normal_keys.is_empty() {
            floor_keys.push(("timer_floor_normal_ns", timer_normal_keys));
        }
        eprintln!("bench: floors done");
    }

    if parts.contains(&"hop") && second != first {
        // Ours against raw iceoryx2, interleaved in rounds (A B A B …): the ratio of the
        // medians per round, and its median and spread over the rounds.
        let mut ratios_per_round = Vec::new();
        for _ in 0..sizes.ratio_rounds {
            let mut p50 = [0u64; 2];
            for (j, transport) in [Transport::Ours, Transport::RawIceoryx2]
                .into_iter()
                .enumerate()
            {
                let config = HopConfig {
                    transport,
                    wake: Wake::BusyPoll,
                    placement: Placement {
                        pinger_core: first,
                        ponger_core: second,
                    },
                    round_trips: sizes.ratio_round_trips,
                    warmup: sizes.warmup / 4,
                };
                let r = hop::run(config, &ns);
                let _ = quadstate_bus::remove_namespace_leftovers(&ns);
                let r = r.map_err(|e| anyhow::anyhow!("hop round {}: {e}", config.name()))?;
                p50[j] = r.half_round_trip_ns.value_at_quantile(0.5);
            }
            ratios_per_round.push(if p50[1] > 0 {
                p50[0] as f64 / p50[1] as f64
            } else {
                f64::NAN
            });
        }
        let mut sorted = ratios_per_round.clone();
        sorted.sort_by(|a, b| a.total_cmp(b));
        let median = sorted.get(sorted.len() / 2).copied().unwrap_or(f64::NAN);
        println!(
            "hop ours / raw iceoryx2 per round (p50 ratio, {} rounds): median {median:.2}, min {:.2}, max {:.2}",
            sorted.len(),
            sorted.first().copied().unwrap_or(f64::NAN),
            sorted.last().copied().unwrap_or(f64::NAN)
        );
        hop_ratio_rounds = serde_json::json!({
            "per_round": ratios_per_round,
            "median": median,
            "min": sorted.first(),
            "max": sorted.last(),
            "round_trips_per_variant_per_round": sizes.ratio_round_trips,
        });
        eprintln!("bench: interleaved hop rounds done");
    }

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
        let estimator_core = run_config.estimator.core;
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
            ("phase", false),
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
                up_args: Vec::new(),
                overrides: Vec::new(),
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
            // The headline figures: the configuration's own wait mode, idle.
            if label == format!("{}_idle", run_config.estimator.wait) {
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

    // The recorder's cost to the estimator: the set in the configuration's wait mode, idle,
    // without and with `quadstate-record`, in rounds that alternate which goes first.
    let mut recorder_rounds = serde_json::Value::Null;
    if parts.contains(&"record") {
        let exe = std::env::current_exe()?;
        let other = cores
            .iter()
            .copied()
            .find(|c| *c != run_config.estimator.core)
            .unwrap_or(run_config.estimator.core);
        let rounds = args.record_rounds.unwrap_or(if args.quick { 2 } else { 4 });
        let mut merged = [
            quadstate_rt::monitor::new_histogram(),
            quadstate_rt::monitor::new_histogram(),
        ];
        let mut per_round = Vec::new();
        let record_dir = args.out.join("record-bench");
        for round in 0..rounds {
            let mut p = [(0.0, 0.0); 2];
            let order = if round % 2 == 0 {
                [false, true]
            } else {
                [true, false]
            };
            for with in order {
                let c = E2eConfig {
                    exe: exe.clone(),
                    base_config: args.config.clone(),
                    work_dir: args.out.clone(),
                    namespace: format!("bench-r-{pid}-{round}{}", u8::from(with)),
                    wait: run_config.estimator.wait.as_str(),
                    hog_core: None,
                    probe_core: other,
                    warmup: sizes.e2e_warmup,
                    measure: sizes.e2e_measure,
                    up_args: if with {
                        vec!["--record".into(), record_dir.clone().into()]
                    } else {
                        Vec::new()
                    },
                    overrides: Vec::new(),
                };
                let r = e2e::run(&c).map_err(|e| anyhow::anyhow!("e2e record {with}: {e}"))?;
                let h = &r.reader_to_published_ns;
                p[usize::from(with)] = (
                    h.value_at_quantile(0.5) as f64 / 1e3,
                    h.value_at_quantile(0.99) as f64 / 1e3,
                );
                merged[usize::from(with)].add(h).ok();
            }
            per_round.push(serde_json::json!({
                "without_p50_us": p[0].0, "with_p50_us": p[1].0,
                "without_p99_us": p[0].1, "with_p99_us": p[1].1,
                "p50_delta_us": p[1].0 - p[0].0, "p99_delta_us": p[1].1 - p[0].1,
            }));
            eprintln!("bench: recorder round {} of {rounds} done", round + 1);
        }
        let _ = std::fs::remove_dir_all(&record_dir);
        let median = |key: &str| {
            let mut v: Vec<f64> = per_round.iter().filter_map(|r| r[key].as_f64()).collect();
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
        };
        recorder_rounds = serde_json::json!({
            "what": "IMU reader sent_ns → estimator sent_ns with and without quadstate-record, interleaved rounds",
            "wait": run_config.estimator.wait.as_str(),
            "median_p50_delta_us": median("p50_delta_us"),
            "median_p99_delta_us": median("p99_delta_us"),
            "per_round": per_round,
        });
        let [without, with] = merged;
        figures.push(Figure::new(
            "e2e_published_recorder_off",
            "IMU reader sent_ns → estimator sent_ns, without the recorder (all rounds)",
            without,
        ));
        figures.push(Figure::new(
            "e2e_published_recorder_on",
            "IMU reader sent_ns → estimator sent_ns, with quadstate-record (all rounds)",
            with,
        ));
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
    plot("floor.png", "The machine's floors", &|f| {
        f.name.starts_with("floor_")
    });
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
        for (k, per_core) in &floor_keys {
            let m: serde_json::Map<String, serde_json::Value> = per_core
                .iter()
                .map(|(core, i)| (core.clone(), figures[*i].json()))
                .collect();
            j.insert((*k).into(), serde_json::Value::Object(m));
        }
        j.insert("hop_ratio_rounds".into(), hop_ratio_rounds);
        j.insert("recorder_rounds".into(), recorder_rounds);
        j.insert("figures".into(), serde_json::Value::Object(all));
        j.insert(
            "figure_order".into(),
            serde_json::json!(figures.iter().map(|f| f.name.clone()).collect::<Vec<_>>()),
        );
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
