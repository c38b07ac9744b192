//! Helpers shared by the integration tests that run the `dpail` binary.

use std::path::Path;
use std::process::Command;

pub const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/maze2d-medium.toml");

pub fn dpail() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dpail"));
    c.env("RUST_LOG", "warn");
    c
}

/// `dpail train` on loopback with `actors` actor processes and no progress line, into `run`.
pub fn train_command(run: &Path, actors: usize) -> Command {
    train_command_for(CONFIG, run, actors)
}

/// [`train_command`] with another task's `config`.
#[allow(dead_code)] // each test binary compiles this module; not all of them use it
pub fn train_command_for(config: &str, run: &Path, actors: usize) -> Command {
    let mut c = dpail();
    c.args([
        "train",
        "--config",
        config,
        "--listen",
        "127.0.0.1:0",
        "--quiet",
    ])
    .arg("--actors")
    .arg(actors.to_string())
    .arg("--run-dir")
    .arg(run);
    c
}

/// Runs `cmd`, which must succeed; its standard output.
#[allow(dead_code)] // each test binary compiles this module; not all of them use it
pub fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("dpail runs");
    assert!(
        out.status.success(),
        "{cmd:?} failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("UTF-8 output")
}

/// Sends `sig` (e.g. "-TERM") to process `pid` with kill(1), which must succeed.
pub fn signal(pid: impl std::fmt::Display, sig: &str) {
    assert!(
        Command::new("kill")
            .args([sig, &pid.to_string()])
            .status()
            .unwrap()
            .success()
    );
}

/// A child process killed when dropped, so that a test failing half-way leaves none behind
/// (an actor started with `--idle-when-finished` would otherwise wait for ever).
#[allow(dead_code)] // each test binary compiles this module; not all of them use it
pub struct Reaped(pub Option<std::process::Child>);

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Some(c) = &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
