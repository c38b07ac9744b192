//! The deployment files, run for real: deploy/podman/play.sh builds the image, plays the
//! Kubernetes manifests under `podman kube play` (learner + 2 actor pods over TLS and a token),
//! deletes an actor pod and the learner pod, and checks the run ends at its last iteration,
//! resumed, with its metrics scraped. It needs root and Debian's podman (`apt-get install
//! podman runc`); where either is missing the test says so and passes without checking
//! anything, so it counts only where it ran.

use std::process::Command;

#[test]
fn the_manifests_train_under_podman_through_pod_deletions() {
    let root = Command::new("id")
        .arg("-u")
        .output()
        .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
    let podman = Command::new("podman").arg("--version").output().is_ok();
    if !(root && podman) {
        eprintln!("SKIPPED (not counted): needs root and podman (root {root}, podman {podman})");
        return;
    }
    let dir = env!("CARGO_MANIFEST_DIR");
    let out = Command::new("bash")
        .arg(format!("{dir}/deploy/podman/play.sh"))
        .env("DPAIL", env!("CARGO_BIN_EXE_dpail"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    let seen: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(seen["iteration"], seen["iterations"], "{seen}");
    assert_eq!(seen["snapshot_version"], seen["iterations"], "{seen}");
    assert_eq!(seen["resumed"], true, "{seen}");
    assert_eq!(seen["metrics_iteration"], "12", "{seen}");
}
