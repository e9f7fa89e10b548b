//! `quadstate mocap-net --config FILE`: the network side of motion-capture source `relay`
//! (`quadstate_proc_mocap::run_net`): it receives the marker stream over UDP, keeps only the
//! configured sender and rigid body and packets that decode, and hands them to the receiver
//! over `mocap.relay_socket`. It opens no bus node: run it as its own user
//! (`quadstate-mocap-net.service`), so code that parses network input cannot reach `command`.
//! Exit codes: 0 on SIGTERM/SIGINT, 2 bad config, 3 the socket could not be set up.

use std::path::PathBuf;

#[derive(clap::Args, Debug, Clone)]
pub struct MocapNetArgs {
    #[arg(long, default_value = "config/robot.toml")]
    config: PathBuf,
}

pub fn run(a: &MocapNetArgs) -> i32 {
    use quadstate_rt::exit_code;
    let config = match quadstate_config::Config::load(&a.config) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("quadstate mocap-net: {e}");
            return exit_code::CONFIG;
        }
    };
    let shutdown = match quadstate_rt::Shutdown::install() {
        Ok(s) => s,
        Err(e) => {
            eprintln!("quadstate mocap-net: cannot install signal handlers: {e}");
            return exit_code::BUS;
        }
    };
    match quadstate_proc_mocap::run_net(&config, &shutdown) {
        Ok((forwarded, refused)) => {
            eprintln!(
                "quadstate mocap-net: stopped; {forwarded} packets forwarded, {refused} refused"
            );
            exit_code::OK
        }
        Err(e @ quadstate_proc_mocap::NetError::Sources(_)) => {
            eprintln!("quadstate mocap-net: {e}");
            exit_code::CONFIG
        }
        Err(e) => {
            eprintln!("quadstate mocap-net: {e}");
            exit_code::BUS
        }
    }
}
