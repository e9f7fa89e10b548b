//! One hop through our bus against the raw iceoryx2 floor, UDP and a Unix socket, busy-poll,
//! across the first two cores (`cargo bench --bench bus_hop`). The full suite, with event
//! wake-up, same-core runs, the process set end to end, files and plots, is `quadstate bench`.

use quadstate_bench::hop::{self, HopConfig, Placement, Transport, Wake};
use quadstate_bench::{table_header, table_row, Figure};
use quadstate_bus::Namespace;

fn main() {
    quadstate_bus::quiet_iceoryx2_logs();
    let cores = quadstate_rt::available_cores();
    let placement = Placement {
        pinger_core: cores.first().copied().unwrap_or(0),
        ponger_core: cores.get(1).or(cores.first()).copied().unwrap_or(0),
    };
    let Ok(ns) = Namespace::new(&format!("bench-hop-{}", std::process::id())) else {
        return;
    };
    println!("{}", table_header());
    for transport in Transport::ALL {
        let config = HopConfig {
            transport,
            wake: Wake::BusyPoll,
            placement,
            round_trips: 100_000,
            warmup: 5_000,
        };
        match hop::run(config, &ns) {
            Ok(r) => println!(
                "{}",
                table_row(&Figure::new(config.name(), "", r.half_round_trip_ns))
            ),
            Err(e) => eprintln!("{}: {e}", config.name()),
        }
        let _ = quadstate_bus::remove_namespace_leftovers(&ns);
    }
}
