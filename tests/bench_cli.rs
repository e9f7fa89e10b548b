//! `quadstate bench --quick` end to end, with the real binaries: every figure the JSON must
//! hold is there and counted, every figure has its `.hgrm` file, the plots decode and are not
//! blank, and the run leaves no shared-memory file and no process behind. No timing asserts:
//! the figures are measurements, reported, not checked against targets.
//! (The process set runs from `config/sim.toml`; the bench gives each run its own namespace.)

use std::process::Command;

fn leftover_shm(prefix: &str) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.starts_with(prefix))
        .collect()
}

#[test]
fn a_quick_bench_writes_every_figure_histogram_and_plot_and_leaves_nothing_behind() {
    let dir = std::env::temp_dir().join(format!("qs-bench-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let json = dir.join("bench.json");
    let child = Command::new(env!("CARGO_BIN_EXE_quadstate"))
        .args(["bench", "--quick", "--config", "config/sim.toml"])
        .arg("--out")
        .arg(&dir)
        .arg("--json")
        .arg(&json)
        .spawn()
        .unwrap();
    let pid = child.id();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "bench failed: {:?}", out.status);

    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in [
        "hop_ns",
        "raw_iceoryx2_hop_ns",
        "udp_hop_ns",
        "uds_hop_ns",
        "e2e_ns",
        "e2e_from_reader_ns",
        "e2e_reader_to_published_ns",
        "estimate_age_at_use_ns",
        "atomic_floor_hop_ns",
    ] {
        let f = &j[key];
        for field in ["p50", "p90", "p99", "p999", "max", "count"] {
            assert!(f[field].as_u64().is_some(), "{key}.{field} missing: {f}");
        }
        assert!(f["count"].as_u64().unwrap() > 100, "{key}: {f}");
        let (p50, p99, max) = (
            f["p50"].as_u64().unwrap(),
            f["p99"].as_u64().unwrap(),
            f["max"].as_u64().unwrap(),
        );
        assert!(0 < p50 && p50 <= p99 && p99 <= max, "{key}: {f}");
    }
    // The machine's floors, per core: a busy loop's longest gap in each millisecond and a
    // 1 kHz timer's lateness, on every core the bench may use.
    let cores = quadstate_rt::available_cores();
    for key in ["stall_floor_ns", "timer_floor_ns"] {
        for core in &cores {
            let f = &j[key][format!("core{core}")];
            for field in ["p50", "p99", "p999", "max", "count"] {
                assert!(f[field].as_u64().is_some(), "{key}.core{core}.{field}: {f}");
            }
            assert!(f["count"].as_u64().unwrap() >= 250, "{key}.core{core}: {f}");
        }
    }
    // Ours against raw iceoryx2 in interleaved rounds (4 with --quick).
    let rounds = j["hop_ratio_rounds"]["per_round"].as_array().unwrap();
    assert_eq!(rounds.len(), 4, "{}", j["hop_ratio_rounds"]);
    assert!(rounds.iter().all(|r| r.as_f64().is_some_and(|r| r > 0.0)));
    let median = j["hop_ratio_rounds"]["median"].as_f64().unwrap();
    let (lo, hi) = (
        j["hop_ratio_rounds"]["min"].as_f64().unwrap(),
        j["hop_ratio_rounds"]["max"].as_f64().unwrap(),
    );
    assert!(lo <= median && median <= hi, "{}", j["hop_ratio_rounds"]);
    // The set without and with the recorder, in rounds alternating which goes first.
    let rec = &j["recorder_rounds"];
    let rounds = rec["per_round"].as_array().unwrap();
    assert_eq!(rounds.len(), 2, "{rec}");
    for r in rounds {
        for k in [
            "without_p50_us",
            "with_p50_us",
            "without_p99_us",
            "with_p99_us",
        ] {
            assert!(r[k].as_f64().is_some_and(|v| v > 0.0), "{k}: {r}");
        }
    }
    assert!(rec["median_p50_delta_us"].as_f64().is_some(), "{rec}");
    for key in ["e2e_published_recorder_off", "e2e_published_recorder_on"] {
        assert!(j["figures"][key]["count"].as_u64().unwrap() > 100, "{key}");
    }
    for key in [
        "ours_over_raw_iceoryx2_p50",
        "udp_over_ours_p50",
        "uds_over_ours_p50",
    ] {
        assert!(j["ratios"][key].as_f64().is_some_and(|r| r > 0.0), "{key}");
    }
    // Every figure has its histogram file, and the file's count is the figure's count.
    let figures = j["figures"].as_object().unwrap();
    assert!(
        figures.len() >= 4 * 2 * 2 * 2 + 8 + 4 * 4,
        "{}",
        figures.len()
    );
    for (name, f) in figures {
        let text = std::fs::read_to_string(dir.join("hgrm").join(format!("{name}.hgrm"))).unwrap();
        let count = f["count"].as_u64().unwrap();
        assert!(
            text.contains(&format!("Total count    = {count:>12}")),
            "{name}: {text}"
        );
    }
    for png in ["hop_busy.png", "hop_event.png", "cycle.png", "e2e.png"] {
        let img = image::open(dir.join(png)).unwrap().to_rgb8();
        let non_white = img.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(non_white > 5_000, "{png} looks blank");
    }
    assert_eq!(
        leftover_shm(&format!("iox2_qs_bench-{pid}")),
        Vec::<String>::new()
    );
    assert_eq!(
        leftover_shm(&format!("iox2_qs_bench-e2e-{pid}-")),
        Vec::<String>::new()
    );
    let _ = std::fs::remove_dir_all(&dir);
}
