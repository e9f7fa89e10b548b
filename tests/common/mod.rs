//! What the end-to-end and fault tests share: the serial lock (each test is a whole process
//! set on a 2-core machine), waiting for a child with a limit, the notify socket a test
//! plays systemd with, and a free loopback port.
#![allow(dead_code)]

use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Child, ExitStatus};
use std::sync::{Mutex, MutexGuard};
use std::time::{Duration, Instant};

static SERIAL: Mutex<()> = Mutex::new(());

/// One process-set test at a time within a test binary.
pub fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// CLOCK_MONOTONIC, ns: the clock every stamp on the bus uses.
pub fn now_ns() -> u64 {
    quadstate_rt::monotonic_now_ns()
}

/// Waits for `child` to exit; kills it and panics after `limit`.
pub fn wait_with_timeout(child: &mut Child, limit: Duration) -> ExitStatus {
    let t0 = Instant::now();
    loop {
        if let Some(s) = child.try_wait().expect("try_wait") {
            return s;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("process {} did not exit within {limit:?}", child.id());
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Sends `sig` to a child this test started and has not reaped.
pub fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as i32, sig) };
}

/// SIGTERM, then the exit status (panics after 10 s).
pub fn term_and_wait(child: &mut Child) -> ExitStatus {
    signal(child, libc::SIGTERM);
    wait_with_timeout(child, Duration::from_secs(10))
}

/// A loopback UDP port that was free a moment ago (bound and released).
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// The socket a test listens on as systemd would (`NOTIFY_SOCKET`).
pub struct NotifySocket {
    sock: UnixDatagram,
}

impl NotifySocket {
    pub fn bind(path: &Path) -> Self {
        let _ = std::fs::remove_file(path);
        let sock = UnixDatagram::bind(path).expect("bind the notify socket");
        sock.set_read_timeout(Some(Duration::from_millis(5)))
            .expect("read timeout");
        Self { sock }
    }

    /// Every message that arrives within `for_ms`, with its arrival time.
    pub fn recv_for(&self, for_ms: u64) -> Vec<(Instant, String)> {
        let mut out = Vec::new();
        let mut buf = [0u8; 1024];
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_millis(for_ms) {
            if let Ok(n) = self.sock.recv(&mut buf) {
                out.push((
                    Instant::now(),
                    String::from_utf8_lossy(&buf[..n]).to_string(),
                ));
            }
        }
        out
    }

    /// Messages without waiting.
    pub fn drain(&self) -> Vec<(Instant, String)> {
        let mut out = Vec::new();
        let mut buf = [0u8; 1024];
        self.sock.set_nonblocking(true).expect("nonblocking");
        while let Ok(n) = self.sock.recv(&mut buf) {
            out.push((
                Instant::now(),
                String::from_utf8_lossy(&buf[..n]).to_string(),
            ));
        }
        self.sock.set_nonblocking(false).expect("blocking");
        out
    }
}
