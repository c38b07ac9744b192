//! The `dpail` command as a user runs it: real processes, real files.

use std::process::Command;

// Only `run_ok` is used here; the other helpers serve the service and eval tests.
#[allow(dead_code)]
mod support;
use support::run_ok;

// Not `support::dpail`, which sets RUST_LOG for the service tests: these check the command's
// output as a user sees it.
fn dpail() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dpail"))
}

#[test]
fn a_reader_closing_the_pipe_early_ends_a_command_quietly() {
    // `dpail env list | head -0`: the pipe's reading end is closed before dpail writes, so
    // its first line meets EPIPE. Rust ignores SIGPIPE, so without care println! panics
    // (exit 101, "failed printing to stdout"); the command is expected to stop quietly.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = dpail()
        .args(["env", "list"])
        .stdout(writer)
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{}: {stderr}", out.status);
    assert!(!stderr.contains("panicked"), "{stderr}");
}

#[derive(serde::Deserialize)]
struct Reference {
    env: String,
    qpos: Vec<f64>,
    qvel: Vec<f64>,
    actions: Vec<Vec<f64>>,
    obs: Vec<Vec<f64>>,
    reward: Vec<f64>,
    terminated: Vec<bool>,
}

fn join(v: &[f64]) -> String {
    v.iter()
        .map(|x| format!("{x:?}"))
        .collect::<Vec<_>>()
        .join(",")
}

#[test]
fn env_rollout_replays_gymnasiums_reference() {
    let dir = tempfile::tempdir().unwrap();
    let refs: Vec<Reference> =
        serde_json::from_str(include_str!("fixtures/gym_reference.json")).unwrap();
    for r in refs {
        let actions = dir.path().join("actions.json");
        std::fs::write(&actions, serde_json::to_string(&r.actions).unwrap()).unwrap();
        let out = run_ok(dpail().args(["env", "rollout", "--env", &r.env]).args([
            format!("--qpos={}", join(&r.qpos)),
            format!("--qvel={}", join(&r.qvel)),
            format!("--actions={}", actions.display()),
        ]));
        let got: serde_json::Value = serde_json::from_str(&out).unwrap();
        let steps = got["obs"].as_array().unwrap().len();
        assert_eq!(
            steps,
            r.obs.len(),
            "{}: stops where gym's episode ends",
            r.env
        );
        for t in 0..steps {
            let rew = got["reward"][t].as_f64().unwrap();
            assert!(
                (rew - r.reward[t]).abs() < 1e-6 * (1.0 + rew.abs()),
                "{} t={t}",
                r.env
            );
            assert_eq!(got["terminated"][t].as_bool().unwrap(), r.terminated[t]);
            assert!(!got["truncated"][t].as_bool().unwrap());
            for (k, y) in r.obs[t].iter().enumerate() {
                let x = got["obs"][t][k].as_f64().unwrap();
                assert!(
                    (x - y).abs() < 1e-6 * (1.0 + y.abs()),
                    "{} t={t} obs[{k}] {x} vs {y}",
                    r.env
                );
            }
        }
    }
}

#[test]
fn env_rollout_from_a_seed_is_deterministic_and_checks_input() {
    let dir = tempfile::tempdir().unwrap();
    let actions = dir.path().join("a.json");
    std::fs::write(&actions, "[[0.1, 0.2], [0.3, -1.0], [1.0, 1.0]]").unwrap();
    let a = actions.display().to_string();
    let rollout = || {
        run_ok(dpail().args([
            "env",
            "rollout",
            "--env",
            "maze2d-medium-v1",
            "--seed",
            "4",
            "--actions",
            &a,
        ]))
    };
    let once = rollout();
    assert_eq!(once, rollout());
    let v: serde_json::Value = serde_json::from_str(&once).unwrap();
    assert_eq!(v["obs"].as_array().unwrap().len(), 3);

    // An action of the wrong size is an error that says what was wrong.
    let out = dpail()
        .args(["env", "rollout", "--env", "ant-v3", "--actions", &a])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected 8 values, got 2"));
}

#[test]
fn demos_generate_then_info() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("medium.safetensors");
    let f = file.display().to_string();
    let out = run_ok(dpail().args([
        "demos",
        "generate",
        "--env",
        "maze2d-medium-v1",
        "--episodes",
        "15",
        "--seed",
        "9",
        "--out",
        &f,
    ]));
    let s: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(s["episodes"], 15);
    assert_eq!(
        s["episodes_per_mode"],
        serde_json::json!({"0": 5, "1": 5, "2": 5})
    );
    let info: serde_json::Value =
        serde_json::from_str(&run_ok(dpail().args(["demos", "info", &f]))).unwrap();
    assert_eq!(info["seed"], 9);
    assert_eq!(info["transitions"], s["transitions"]);

    // The same seed gives the same file, byte for byte.
    let file2 = dir.path().join("again.safetensors");
    run_ok(
        dpail()
            .args([
                "demos",
                "generate",
                "--episodes",
                "15",
                "--seed",
                "9",
                "--out",
            ])
            .arg(&file2),
    );
    let same = std::fs::read(&file).unwrap() == std::fs::read(&file2).unwrap();
    assert!(same, "two runs with seed 9 wrote different files");

    // A corrupt file is refused with a clear message.
    let mut bytes = std::fs::read(&file).unwrap();
    let n = bytes.len();
    bytes[n - 1] ^= 0xff;
    std::fs::write(&file2, &bytes).unwrap();
    let out = dpail()
        .args(["demos", "info"])
        .arg(&file2)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("corrupt"));
}

/// An expert from `dpail experts train` (small networks, 2000 steps), lengthened with
/// `--resume`, evaluated, and recorded into a two-episode dataset by `dpail demos generate`;
/// the shipped HalfCheetah dataset reads back with both modes.
#[test]
fn experts_train_resume_and_record_demonstrations() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("expert");
    let small = [
        "--set",
        "expert.random_steps=500",
        "--set",
        "sac.hidden=[32, 32]",
        "--set",
        "sac.batch_size=64",
        "--set",
        "expert.eval_every=1000",
        "--set",
        "expert.eval_episodes=1",
    ];
    let out = run_ok(
        dpail()
            .args([
                "experts",
                "train",
                "--env",
                "halfcheetah-v3",
                "--mode",
                "1",
                "--steps",
                "2000",
            ])
            .arg("--run-dir")
            .arg(&run)
            .args(small),
    );
    let last: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(
        (last["step"].as_u64(), last["mode"].as_u64()),
        (Some(2000), Some(1))
    );
    assert!(run.join("learning_curve.png").exists() && run.join("expert.safetensors").exists());
    // Starting over an existing run is refused; --resume lengthens it.
    let again = dpail()
        .args(["experts", "train", "--env", "halfcheetah-v3", "--run-dir"])
        .arg(&run)
        .output()
        .unwrap();
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
    let out = run_ok(
        dpail()
            .args([
                "experts",
                "train",
                "--resume",
                "--steps",
                "3000",
                "--run-dir",
            ])
            .arg(&run),
    );
    assert!(out.contains("\"step\":3000"), "{out}");
    let eval: serde_json::Value = serde_json::from_str(&run_ok(
        dpail()
            .args(["experts", "eval", "--episodes", "1"])
            .arg(&run),
    ))
    .unwrap();
    assert_eq!(eval["mode"], 1);
    let demos = dir.path().join("demos.safetensors");
    let info: serde_json::Value = serde_json::from_str(&run_ok(
        dpail()
            .args([
                "demos",
                "generate",
                "--env",
                "halfcheetah-v3",
                "--episodes",
                "2",
                "--expert",
            ])
            .arg(&run)
            .arg("--out")
            .arg(&demos),
    ))
    .unwrap();
    assert_eq!(info["episodes"], 2);
    assert_eq!(info["episodes_per_mode"]["1"], 2);
    assert_eq!(info["transitions"], 2000);
    // The dataset in the repository: both modes, 10 episodes each.
    let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data/demos/halfcheetah-v3.safetensors");
    let info: serde_json::Value =
        serde_json::from_str(&run_ok(dpail().args(["demos", "info"]).arg(&shipped))).unwrap();
    assert_eq!(info["episodes_per_mode"]["0"], 10);
    assert_eq!(info["episodes_per_mode"]["1"], 10);
    assert!(info["expert_progress"][0].as_f64().unwrap() > 4200.0);
    // Walker2d's: the bars (mean return +x ≥ 3500, −x ≥ 3000), no episode ended early.
    let walker = shipped.with_file_name("walker2d-v3.safetensors");
    let w: serde_json::Value =
        serde_json::from_str(&run_ok(dpail().args(["demos", "info"]).arg(&walker))).unwrap();
    assert_eq!(
        w["episodes_per_mode"],
        serde_json::json!({"0": 10, "1": 10})
    );
    assert!(
        w["episode_lengths"]
            .as_array()
            .unwrap()
            .iter()
            .all(|l| l == 1000),
        "{w}"
    );
    let ret = |m: usize| w["expert_return"][m].as_f64().unwrap();
    assert!(ret(0) >= 3500.0 && ret(1) >= 3000.0, "{w}");
    // Ant's: every direction's mean return ≥ 2500 and ≥ 100 m travelled in it, 1000 steps each.
    let info_of = |name: &str| -> serde_json::Value {
        let f = shipped.with_file_name(name);
        serde_json::from_str(&run_ok(dpail().args(["demos", "info"]).arg(&f))).unwrap()
    };
    let ant = info_of("ant-v3.safetensors");
    for m in 0..4 {
        assert_eq!(ant["episodes_per_mode"][m.to_string()], 10, "{ant}");
        assert!(ant["expert_return"][m].as_f64().unwrap() >= 2500.0, "{ant}");
        assert!(
            ant["reached"][m.to_string()]["mean_travelled"]
                .as_f64()
                .unwrap()
                >= 100.0
        );
    }
    assert!(
        ant["episode_lengths"]
            .as_array()
            .unwrap()
            .iter()
            .all(|l| l == 1000)
    );
    // AntGoal's: each goal reached within 0.5 in at least 9 of its 10 episodes.
    let goal = info_of("antgoal-v3.safetensors");
    for m in 0..8 {
        let r = &goal["reached"][m.to_string()];
        assert_eq!(r["episodes"], 10, "{goal}");
        assert!(r["goal_reached"].as_u64().unwrap() >= 9, "{goal}");
    }
    // Its picture: a PNG of 1500 × 460 pixels.
    let png = dir.path().join("halfcheetah.png");
    run_ok(
        dpail()
            .args(["demos", "plot"])
            .arg(&shipped)
            .arg("--out")
            .arg(&png),
    );
    let head = std::fs::read(&png).unwrap();
    assert_eq!(&head[1..4], b"PNG");
    let (w, h) = (
        u32::from_be_bytes(head[16..20].try_into().unwrap()),
        u32::from_be_bytes(head[20..24].try_into().unwrap()),
    );
    assert_eq!((w, h), (1500, 460));
}

/// `demos generate --mpc`: the planner records every mode with the settings given by `--set`,
/// and a leftover partial recording of other settings is refused, not mixed in.
#[test]
fn demos_generate_with_the_planner_records_and_guards_its_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("hc-mpc.safetensors");
    let args = |out: &std::path::Path| {
        let mut c = dpail();
        c.args([
            "demos",
            "generate",
            "--env",
            "halfcheetah-v3",
            "--mpc",
            "--episodes",
            "1",
        ])
        .args(["--set", "mpc.horizon=3", "--set", "mpc.samples=2", "--out"])
        .arg(out);
        c
    };
    let s: serde_json::Value = serde_json::from_str(&run_ok(&mut args(&out))).unwrap();
    assert_eq!(s["generator"], "mpc");
    assert_eq!(s["episodes_per_mode"], serde_json::json!({"0": 1, "1": 1}));
    assert_eq!(s["params"]["experts"][1]["mpc"]["horizon"], 3);
    assert!(
        !dir.path().join("hc-mpc.safetensors.partial").exists(),
        "the partial file is removed once the dataset is written"
    );
    // A partial file from another recording (another seed): refused with its name, nothing
    // written.
    let other = dir.path().join("other.safetensors");
    std::fs::copy(&out, dir.path().join("other.safetensors.partial")).unwrap();
    let o = args(&other).args(["--seed", "1"]).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("other.safetensors.partial") && err.contains("other settings"),
        "{err}"
    );
    // A finished dataset of another recording is refused too, and left as it was.
    let before = std::fs::read(&out).unwrap();
    let o = args(&out).args(["--seed", "1"]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("other settings"));
    assert_eq!(std::fs::read(&out).unwrap(), before);
    // The same recording run again with a tilt limit its kept tries pass (a planning cheetah
    // pitches by more than 0.001 rad) redoes them in place with the next try.
    let s: serde_json::Value = serde_json::from_str(&run_ok(args(&out).args([
        "--max-tilt",
        "0.001",
        "--max-attempts",
        "2",
    ])))
    .unwrap();
    assert_eq!(s["params"]["max_tilt"], 0.001);
    assert_eq!(s["params"]["early_ends_redone"], serde_json::json!([1, 1]));
    assert!(!other.exists());
    // Settings outside [mpc] are refused.
    let o = dpail()
        .args([
            "demos",
            "generate",
            "--env",
            "halfcheetah-v3",
            "--mpc",
            "--set",
            "learner.seed=1",
            "--out",
        ])
        .arg(&other)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("only mpc.KEY=VALUE"));
}

/// The shipped +x Ant expert.
const ANT_EXPERT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/data/experts/ant-v3/mode0.safetensors"
);

/// `dpail experts eval --env E --mode M` runs an expert in another task of the same spaces
/// (the Ant's +x expert on AntGoal's goal 0, as its transfer is checked) and refuses one whose
/// spaces differ, or a mode the task does not have.
#[test]
fn an_expert_is_evaluated_in_another_task_of_the_same_spaces_only() {
    let expert = ANT_EXPERT;
    let out = run_ok(dpail().args([
        "experts",
        "eval",
        expert,
        "--episodes",
        "1",
        "--env",
        "antgoal-v3",
        "--mode",
        "0",
    ]));
    let v: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(v["env"], "antgoal-v3", "{v}");
    assert_eq!(v["trained_for"], "ant-v3", "{v}");
    assert_eq!(v["returns"].as_array().map(Vec::len), Some(1), "{v}");
    for (env, mode, want) in [
        ("halfcheetah-v3", "0", "not for halfcheetah-v3"),
        ("antgoal-v3", "8", "mode 8 out of range"),
    ] {
        let out = dpail()
            .args(["experts", "eval", expert, "--env", env, "--mode", mode])
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{err}");
    }
}

/// `dpail demos generate --env antgoal-v3 --expert <the Ant's +x expert>` walks it to the goals
/// asked for, steered, each episode walking there and staying for its 1000 steps; two experts
/// are refused (one walks to every goal).
#[test]
fn the_ant_expert_records_antgoal_demonstrations_steered() {
    let expert = ANT_EXPERT;
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("antgoal.safetensors");
    let file_s = file.to_str().unwrap();
    let out = run_ok(dpail().args([
        "demos",
        "generate",
        "--env",
        "antgoal-v3",
        "--expert",
        expert,
        "--modes",
        "1,6",
        "--episodes",
        "2",
        "--seed",
        "3",
        "--max-attempts",
        "3",
        "--out",
        file_s,
    ]));
    let v: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(v["generator"], "sac-expert-steered", "{v}");
    assert_eq!(v["episodes"], 4, "{v}");
    for goal in ["1", "6"] {
        assert_eq!(v["reached"][goal]["goal_reached"], 2, "{v}");
    }
    assert!(
        v["episode_lengths"]
            .as_array()
            .unwrap()
            .iter()
            .all(|l| l.as_u64() == Some(1000)),
        "{v}"
    );
    assert_eq!(v["params"]["experts"][1]["method"], "steered", "{v}");
    let out = dpail()
        .args([
            "demos",
            "generate",
            "--env",
            "antgoal-v3",
            "--expert",
            expert,
            "--expert",
            expert,
            "--out",
            file_s,
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("give it alone"), "{err}");
    // The refused command left the dataset as it was.
    let after = dpail_data::Dataset::read(&file).unwrap();
    assert_eq!(after.episodes.len(), 4);
}

/// The first bench record's `blas_core` (the kernel family OpenBLAS runs) with these
/// environment variables.
#[cfg(all(feature = "openblas", target_arch = "x86_64"))]
fn blas_core_with(vars: &[(&str, &str)]) -> serde_json::Value {
    let mut cmd = dpail();
    // SAC's update runs its products on OpenBLAS; one short window of one thread.
    cmd.args([
        "bench",
        "sac",
        "--seconds",
        "0.01",
        "--runs",
        "1",
        "--threads",
        "1",
    ])
    .env_remove("OPENBLAS_CORETYPE")
    .env_remove("DPAIL_OPENBLAS_CORETYPE")
    .envs(vars.iter().copied());
    let out = run_ok(&mut cmd);
    let first = out.lines().next().expect("a bench record");
    let rec: serde_json::Value = serde_json::from_str(first).unwrap();
    rec["blas_core"].clone()
}

#[cfg(all(feature = "openblas", target_arch = "x86_64"))]
#[test]
fn openblas_kernels_follow_the_cpu_not_the_hosts_coretype() {
    use std::arch::is_x86_feature_detected as has;
    let expected = if has!("avx512f")
        && has!("avx512cd")
        && has!("avx512bw")
        && has!("avx512dq")
        && has!("avx512vl")
    {
        "SkylakeX"
    } else if has!("avx2") && has!("fma") {
        "Haswell"
    } else {
        eprintln!("SKIPPED: a CPU without AVX2 leaves OpenBLAS its own choice; not counted");
        return;
    };
    // The test command installs OpenBLAS, so the records name its kernels.
    assert_eq!(blas_core_with(&[]), expected);
    // A host-wide OPENBLAS_CORETYPE (this project's hosts set Haswell) does not change it...
    let other = if expected == "Haswell" {
        "Sandybridge"
    } else {
        "Haswell"
    };
    assert_eq!(blas_core_with(&[("OPENBLAS_CORETYPE", other)]), expected);
    // ...and DPAIL_OPENBLAS_CORETYPE does.
    assert_eq!(
        blas_core_with(&[
            ("OPENBLAS_CORETYPE", expected),
            ("DPAIL_OPENBLAS_CORETYPE", other)
        ]),
        other
    );
}
