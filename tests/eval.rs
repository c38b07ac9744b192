//! Evaluation and pictures on a real (tiny) run: `dpail train`, then `dpail eval` and
//! `dpail plot` as a user runs them.

use std::process::Command;

const CONFIG: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/maze2d-medium.toml");

fn dpail() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dpail"));
    c.env("RUST_LOG", "warn");
    c
}

fn ok(c: &mut Command) -> serde_json::Value {
    let out = c.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout).to_string();
    serde_json::from_str(text.lines().last().unwrap()).unwrap()
}

/// Width and height from a PNG's IHDR chunk, after checking the signature.
fn png_size(path: &std::path::Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert_eq!(
        &b[..8],
        b"\x89PNG\r\n\x1a\n",
        "{} is not a PNG",
        path.display()
    );
    assert_eq!(&b[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes(b[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn eval_json_has_the_protocol_fields_and_plots_are_pngs() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let sets = [
        "model.dim=8",
        "model.dim_mults=[1,2]",
        "model.horizon=8",
        "model.steps=5",
        "learner.iterations=2",
        "learner.transitions_per_iteration=300",
        "learner.updates_per_iteration=2",
        "learner.batch_size=8",
        "actor.num_envs=2",
        "actor.execute=8",
        "actor.subtrajectory_len=16",
        "learner.checkpoint_every=1",
        "eval.every=1",
        "eval.episodes=2",
    ];
    let mut train = dpail();
    train.args([
        "train",
        "--config",
        CONFIG,
        "--listen",
        "127.0.0.1:0",
        "--actors",
        "1",
        "--quiet",
    ]);
    train.arg("--run-dir").arg(&run);
    for s in sets {
        train.args(["--set", s]);
    }
    ok(&mut train);
    // Evaluation ran during training, in its own process, on a checkpoint's policy.
    let evals = std::fs::read_to_string(run.join("evals.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(evals.lines().next().unwrap()).unwrap();
    assert!(first["version"].as_u64().is_some_and(|v| v >= 1), "{first}");
    assert!(first["score"].as_f64().is_some_and(f64::is_finite));
    let printed = ok(dpail()
        .args(["eval", "--episodes", "3", "--seeds", "2", "--run"])
        .arg(&run));
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("eval.json")).unwrap()).unwrap();
    for k in ["score", "entropy", "mmd"] {
        let m = e[k]["mean"].as_f64().unwrap_or_else(|| panic!("{k}: {e}"));
        assert!(m.is_finite() && m >= 0.0, "{k} = {m}");
        assert!(e[k]["stderr"].as_f64().is_some());
        assert_eq!(printed[k], e[k]);
    }
    assert!(e["score"]["mean"].as_f64().unwrap() <= 1.0);
    assert!(e["entropy"]["mean"].as_f64().unwrap() <= 3f64.ln() + 1e-9);
    assert_eq!(
        (e["episodes"].as_u64(), e["seeds"].as_u64()),
        (Some(3), Some(2))
    );
    assert_eq!(e["per_seed"].as_array().unwrap().len(), 2);
    assert_eq!(e["version"], 2, "the evaluated snapshot version: {e}");
    assert!(
        e["checkpoint"]
            .as_str()
            .unwrap()
            .ends_with("policy.safetensors")
    );
    assert_eq!(e["mmd_bandwidths"].as_array().unwrap().len(), 20);

    let p = ok(dpail().arg("plot").arg(&run));
    assert_eq!(p["pictures"].as_array().unwrap().len(), 2);
    assert_eq!(png_size(&run.join("learning_curves.png")), (1400, 900));
    // Two maze panels of 8 × 8 cells of 70 px, plus margins.
    assert_eq!(
        png_size(&run.join("trajectories.png")),
        (2 * 8 * 70 + 40, 8 * 70 + 60)
    );
}
