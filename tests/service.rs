//! The actor–learner service as users run it: real learner and actor processes, real gRPC on
//! loopback, real iceoryx2 shared memory.

use std::path::Path;
use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

use dpail_proto::{self as proto, learner_client::LearnerClient};
use serde_json::Value;

mod support;
use support::{CONFIG, Reaped, dpail, run_ok, signal, train_command, train_command_for};

/// A model and budget small enough for a test to train in seconds.
fn tiny(transport: &str, iterations: u64, per_iteration: u64) -> Vec<String> {
    [
        "model.dim=8",
        "model.dim_mults=[1,2]",
        "model.horizon=8",
        "model.steps=10",
        "learner.updates_per_iteration=5",
        "learner.batch_size=16",
        "learner.checkpoint_every=1",
        "actor.num_envs=4",
        "actor.execute=8",
        "actor.subtrajectory_len=32",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([
        format!("actor.transport={transport}"),
        format!("learner.iterations={iterations}"),
        format!("learner.transitions_per_iteration={per_iteration}"),
    ])
    .flat_map(|s| ["--set".to_string(), s])
    .collect()
}

/// The learner's address, once it is serving (it writes learner.json after binding).
fn wait_for_learner(run_dir: &Path, child: &mut Child) -> String {
    let start = Instant::now();
    loop {
        if let Ok(Some(st)) = child.try_wait() {
            panic!("process exited early: {st}");
        }
        if let Ok(text) = std::fs::read_to_string(run_dir.join("learner.json")) {
            let v: Value = serde_json::from_str(&text).unwrap();
            return v["listen"].as_str().unwrap().to_string();
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "learner never served"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn status(addr: &str) -> Value {
    serde_json::from_str(&run_ok(dpail().args(["status", "--json", "--addr", addr]))).unwrap()
}

fn last_json_line(out: &[u8]) -> Value {
    let text = String::from_utf8_lossy(out);
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| {
            panic!("no JSON summary in:\n{text}");
        });
    serde_json::from_str(line).unwrap()
}

fn metrics_versions(run_dir: &Path) -> Vec<u64> {
    metrics_u64(run_dir, "version")
}

/// One whole-number field of every line of a run's `metrics.jsonl`.
fn metrics_u64(run_dir: &Path, key: &str) -> Vec<u64> {
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            serde_json::from_str::<Value>(l).unwrap()[key]
                .as_u64()
                .unwrap_or_else(|| panic!("{key} in {l}"))
        })
        .collect()
}

fn learner(run_dir: &Path, args: &[String]) -> Child {
    dpail()
        .args([
            "learner",
            "--config",
            CONFIG,
            "--listen",
            "127.0.0.1:0",
            "--linger-s",
            "10",
        ])
        .arg("--run-dir")
        .arg(run_dir)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn actor(addr: &str, slot: u32, args: &[String]) -> Child {
    dpail()
        .args(["actor", "--config", CONFIG, "--learner", addr])
        .args(["--slot", &slot.to_string()])
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

#[test]
fn two_actors_three_iterations_over_grpc_and_shared_memory() {
    for transport in ["grpc", "shm"] {
        let dir = tempfile::tempdir().unwrap();
        let run_dir = dir.path().join("run");
        let args = tiny(transport, 3, 1500);
        let mut l = learner(&run_dir, &args);
        let addr = wait_for_learner(&run_dir, &mut l);
        let actors: Vec<Child> = (0..2).map(|i| actor(&addr, i, &args)).collect();
        let sent: Vec<(u32, Value)> = actors
            .into_iter()
            .map(|a| {
                let pid = a.id();
                let out = a.wait_with_output().unwrap();
                assert!(out.status.success(), "{transport}: actor failed");
                (pid, last_json_line(&out.stdout))
            })
            .collect();
        // The learner lingers after the run: its final status is what the actors sent.
        let s = status(&addr);
        assert_eq!(s["phase"], "finished", "{transport}: {s}");
        assert_eq!(s["iteration"], 3);
        assert_eq!(s["snapshot_version"], 3);
        let actors = s["actors"].as_array().unwrap();
        assert_eq!(actors.len(), 2, "{transport}: {s}");
        let mut total = 0;
        for (pid, summary) in &sent {
            assert_eq!(summary["finished"], true);
            let a = actors
                .iter()
                .find(|a| a["pid"].as_u64() == Some(*pid as u64))
                .unwrap_or_else(|| panic!("{transport}: actor {pid} not in status {s}"));
            assert_eq!(a["transport"], transport);
            let took = a["transitions"].as_u64().unwrap();
            assert!(
                took > 0,
                "{transport}: actor {pid} contributed nothing: {s}"
            );
            total += took;
            let accounted = took
                + a["surplus_transitions"].as_u64().unwrap()
                + a["stale_transitions"].as_u64().unwrap();
            assert_eq!(
                accounted,
                summary["transitions_sent"].as_u64().unwrap(),
                "{transport}: learner's count for actor {pid} differs from what it sent: {s} vs {summary}"
            );
        }
        assert_eq!(s["transitions_total"].as_u64().unwrap(), total);
        assert!(total >= 3 * 1500);
        assert!(
            s["rejected"]
                .as_object()
                .unwrap()
                .get("non_finite")
                .is_none()
        );
        let out = l.wait_with_output().unwrap();
        assert!(out.status.success());
        let summary = last_json_line(&out.stdout);
        assert_eq!(
            (
                summary["iteration"].as_u64(),
                summary["completed"].as_bool()
            ),
            (Some(3), Some(true))
        );
        assert_eq!(metrics_versions(&run_dir), vec![1, 2, 3], "{transport}");
        assert!(run_dir.join("policy.safetensors").is_file());
    }
}

fn train(run_dir: &Path, args: &[String]) -> Child {
    train_command(run_dir, 2)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn wait_until(addr: &str, what: &str, mut ok: impl FnMut(&Value) -> bool) -> Value {
    let start = Instant::now();
    loop {
        if let Ok(out) = dpail().args(["status", "--json", "--addr", addr]).output()
            && out.status.success()
        {
            let s: Value = serde_json::from_slice(&out.stdout).unwrap();
            if ok(&s) {
                return s;
            }
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "timed out waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(30));
    }
}

/// Waits until both actors are sending in the middle of an iteration; the first one's pid.
fn an_actor_mid_iteration(addr: &str) -> u64 {
    let s = wait_until(addr, "both actors mid-iteration", |s| {
        s["phase"] == "collecting"
            && s["actors"].as_array().is_some_and(|a| a.len() == 2)
            && s["transitions_this_iteration"].as_u64() > Some(0)
    });
    s["actors"][0]["pid"].as_u64().unwrap()
}

#[test]
fn killed_actor_is_restarted_and_the_run_completes() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut t = train(&run_dir, &tiny("shm", 4, 4000));
    let addr = wait_for_learner(&run_dir, &mut t);
    let pid = an_actor_mid_iteration(&addr);
    signal(pid, "-9");
    let summary = finished(t);
    assert_eq!(summary["completed"], true, "{summary}");
    assert_eq!(summary["iteration"], 4);
    assert!(
        summary["actor_restarts"].as_u64().unwrap() >= 1,
        "{summary}"
    );
    assert_eq!(metrics_versions(&run_dir), vec![1, 2, 3, 4]);
}

/// In lockstep every iteration waits for every slot. A slot whose actor fails with its
/// restarts used up can never send again, so the run stops with an error that says so, and its
/// checkpoint stays for `--resume` (before, the run waited for that slot for ever).
#[test]
fn a_lockstep_slot_past_its_restarts_stops_the_run_and_keeps_its_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let t = train_command(&run_dir, 2)
        .args(tiny("shm", 200, 2000))
        .args(["--max-restarts", "0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut t = Reaped(Some(t));
    let addr = wait_for_learner(&run_dir, t.0.as_mut().unwrap());
    let s = wait_until(&addr, "an iteration done, both actors collecting", |s| {
        s["iteration"].as_u64() >= Some(1)
            && s["phase"] == "collecting"
            && s["actors"].as_array().is_some_and(|a| a.len() == 2)
    });
    let pid = s["actors"][0]["pid"].as_u64().unwrap();
    signal(pid, "-9");
    let start = Instant::now();
    let status = loop {
        if let Some(st) = t.0.as_mut().unwrap().try_wait().unwrap() {
            break st;
        }
        assert!(
            start.elapsed() < Duration::from_secs(90),
            "the run still waits for a slot that cannot come back"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let out = t.0.take().unwrap().wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!status.success(), "{stderr}");
    assert!(
        stderr.contains("lockstep") && stderr.contains("--resume"),
        "{stderr}"
    );
    let kept = std::fs::read_dir(run_dir.join("checkpoints"))
        .unwrap()
        .count();
    assert!(kept >= 1, "no checkpoint kept");
}

/// A frozen actor (SIGSTOP) keeps its process and its TCP connection. The learner's keepalive
/// drops the connection, so the actor stops holding its slot, and `dpail train` kills and
/// restarts the process: in lockstep the run could not end without that slot.
#[test]
fn a_frozen_actor_loses_its_slot_and_is_restarted() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut t = train(&run_dir, &tiny("shm", 3, 2000));
    let addr = wait_for_learner(&run_dir, &mut t);
    let pid = an_actor_mid_iteration(&addr);
    let frozen = Instant::now();
    signal(pid, "-STOP");
    wait_until(&addr, "the learner to drop the frozen actor", |s| {
        s["actors"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a["pid"].as_u64() == Some(pid) && a["live"] == false)
    });
    let dropped = frozen.elapsed();
    // Keepalive: a PING every 5 s, dropped 10 s after one goes unanswered.
    assert!(
        dropped < Duration::from_secs(40),
        "dropped after {dropped:?}"
    );
    let summary = finished(t);
    assert_eq!(summary["completed"], true, "{summary}");
    assert_eq!(summary["iteration"], 3);
    assert!(
        summary["actor_restarts"].as_u64().unwrap() >= 1,
        "{summary}"
    );
    assert!(
        !Path::new(&format!("/proc/{pid}")).exists(),
        "the frozen process was left behind"
    );
}

/// What a run's metrics say it learned, iteration by iteration (no timings).
fn learning(run_dir: &Path) -> Vec<Value> {
    let keys = [
        "iteration",
        "transitions",
        "generated_windows",
        "surplus_transitions",
        "loss",
        "l_expert",
        "l_generated",
        "gap_expert",
        "gap_generated",
        "grad_norm",
        "arg_expert",
        "arg_generated",
        "saturated_generated",
        "grad_norm_expert",
        "grad_norm_generated",
    ];
    std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: Value = serde_json::from_str(l).unwrap();
            keys.iter().map(|k| v[*k].clone()).collect()
        })
        .collect()
}

/// Two complete runs `a` and `b` from the same arguments: what each learned per iteration.
fn two_runs(dir: &Path, args: &[String]) -> Vec<Vec<Value>> {
    ["a", "b"]
        .iter()
        .map(|name| {
            let run = dir.join(name);
            let summary = finished(train(&run, args));
            assert_eq!(summary["completed"], true, "{summary}");
            learning(&run)
        })
        .collect()
}

/// `dpail train` collects from its actors in lockstep: each slot sends its share of every
/// iteration and no more, so two runs from one seed learn the same thing however the two
/// actor processes happen to be scheduled.
#[test]
fn lockstep_runs_reproduce_from_their_seed() {
    let dir = tempfile::tempdir().unwrap();
    // 1000 per iteration: 500 per slot, sent as 4 rounds of 4 environments × 32 transitions.
    let runs = two_runs(dir.path(), &tiny("shm", 3, 1000));
    assert_eq!(runs[0].len(), 3);
    for it in &runs[0] {
        assert_eq!(
            it[1],
            2 * 512,
            "each slot sends whole rounds up to its share: {it}"
        );
        assert_eq!(it[3], 0, "no actor sends past its share: {it}");
        // The terms' diagnostics: ordered quantiles, a fraction, each term's gradient norm.
        // This tiny run's generated windows are all saturated (arguments in the hundreds), and
        // a saturated term gives no gradient.
        let q: Vec<f64> = it[11]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert!(q.len() == 3 && q[0] <= q[1] && q[1] <= q[2], "{it}");
        let (saturated, g_expert, g_generated) = (
            it[12].as_f64().unwrap(),
            it[13].as_f64().unwrap(),
            it[14].as_f64().unwrap(),
        );
        assert!((0.0..=1.0).contains(&saturated), "{it}");
        assert!(g_expert > 0.0 && g_generated >= 0.0, "{it}");
        if saturated == 1.0 {
            assert!(
                g_generated <= 1e-6 * g_expert,
                "saturated, yet a gradient: {it}"
            );
        }
    }
    assert_eq!(runs[0], runs[1]);
}

/// Waits for a `dpail train`, which must exit cleanly; its summary line.
fn finished(t: Child) -> Value {
    let out = t.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    last_json_line(&out.stdout)
}

/// SIGTERM to a `dpail train`, which must then exit cleanly; its summary line.
fn terminate(t: Child) -> Value {
    signal(t.id(), "-TERM");
    finished(t)
}

/// `dpail train --resume` on a run folder (its saved config), with 2 actors.
fn resume_command(run_dir: &Path) -> std::process::Command {
    let mut c = dpail();
    c.args(["train", "--resume", "--listen", "127.0.0.1:0"])
        .args(["--actors", "2", "--quiet", "--run-dir"])
        .arg(run_dir);
    c
}

/// `dpail train --resume` on a run folder (its saved config), to the end; its summary line.
fn resume(run_dir: &Path) -> Value {
    let out = resume_command(run_dir).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    last_json_line(&out.stdout)
}

#[test]
fn resumed_run_ends_where_an_uninterrupted_one_does() {
    let dir = tempfile::tempdir().unwrap();
    let args = tiny("shm", 4, 2000);
    let whole = dir.path().join("whole");
    let a = finished(train(&whole, &args));

    let stopped = dir.path().join("stopped");
    let mut t = train(&stopped, &args);
    let addr = wait_for_learner(&stopped, &mut t);
    let s = wait_until(&addr, "iteration 2", |s| s["iteration"].as_u64() >= Some(2));
    assert_eq!(
        (s["method"].as_str(), s["policy_kind"].as_str()),
        (Some("dpail"), Some("diffusion")),
        "{s}"
    );
    let b = terminate(t);
    assert_eq!(
        b["completed"], false,
        "the stop came too late to test resuming: {b}"
    );
    let reached = b["iteration"].as_u64().unwrap();
    assert!((2..4).contains(&reached));

    let c = resume(&stopped);
    assert_eq!(c["completed"], true);
    assert_eq!(
        (c["iteration"].clone(), c["version"].clone()),
        (a["iteration"].clone(), a["version"].clone())
    );
    assert_eq!(c["run_id"], b["run_id"], "a resumed run keeps its id");
    assert_eq!(metrics_versions(&stopped), vec![1, 2, 3, 4]);
}

/// A Diffusion-BC warm start runs while the learner serves: status shows its progress before
/// any snapshot exists and actors wait for the snapshot it ends with. A stop during it is
/// prompt, a resume runs it again, and its result is saved as iteration 0.
#[test]
fn warm_start_is_served_with_progress_stops_promptly_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut args = tiny("shm", 2, 1000);
    args.extend(["--set".into(), "learner.warm_start_steps=2000".into()]);
    let mut t = train(&run_dir, &args);
    let addr = wait_for_learner(&run_dir, &mut t);
    let s = wait_until(&addr, "warm-start progress", |s| {
        s["warm_start"]["step"].as_u64() > Some(0)
    });
    assert_eq!(s["phase"], "warm start", "{s}");
    assert_eq!(s["snapshot_version"], Value::Null, "{s}");
    assert_eq!(s["warm_start"]["steps"], 2000, "{s}");
    assert_eq!(s["warm_start"]["done"], false, "{s}");
    assert!(s["warm_start"]["loss"].as_f64().is_some_and(f64::is_finite));
    let stopped = terminate(t);
    assert_eq!(
        (stopped["completed"].clone(), stopped["iteration"].clone()),
        (Value::Bool(false), Value::from(0)),
        "{stopped}"
    );
    assert!(!run_dir.join("checkpoints/iter-000000.ckpt").exists());

    let summary = resume(&run_dir);
    assert_eq!(summary["completed"], true, "{summary}");
    assert_eq!(metrics_versions(&run_dir), vec![1, 2]);
    assert!(run_dir.join("checkpoints/iter-000000.ckpt").exists());
}

fn sub(actor_id: u32, version: u64, t: usize) -> proto::SubtrajectoryMessage {
    proto::SubtrajectoryMessage {
        actor_id,
        version,
        seed: 0,
        obs_dim: 4,
        act_dim: 2,
        states: vec![0.1; 4 * t],
        actions: vec![0.0; 2 * t],
        episode_starts: vec![],
        terminal_ends: vec![],
        episode_codes: vec![],
    }
}

/// A registration for the test config's task (maze2d-medium) over gRPC, asking for `slot`.
fn maze_registration(slot: Option<u32>) -> proto::RegisterRequest {
    proto::RegisterRequest {
        env: "maze2d-medium-v1".into(),
        obs_dim: 4,
        act_dim: 2,
        transport: "grpc".into(),
        pid: 4242,
        slot,
        ..Default::default()
    }
}

/// Pushes one subtrajectory on a fresh stream; returns the refusal status, if any.
async fn push_one(
    client: &mut LearnerClient<tonic::transport::Channel>,
    msg: proto::SubtrajectoryMessage,
) -> Option<tonic::Status> {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tx.send(msg).await.unwrap();
    drop(tx);
    let mut acks = match client
        .push_subtrajectories(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
    {
        Ok(r) => r.into_inner(),
        Err(s) => return Some(s),
    };
    loop {
        match acks.message().await {
            Ok(Some(_)) => continue,
            Ok(None) => return None,
            Err(s) => return Some(s),
        }
    }
}

#[test]
fn bad_input_is_refused_counted_and_the_run_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let args = tiny("shm", 2, 1000);
    let mut l = learner(&run_dir, &args);
    let addr = wait_for_learner(&run_dir, &mut l);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let url = format!("http://{addr}");
        let channel = tonic::transport::Endpoint::from_shared(url)
            .unwrap()
            .connect()
            .await
            .unwrap();

        // Health and reflection answer stock clients.
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        let start = Instant::now();
        loop {
            let r = health
                .check(tonic_health::pb::HealthCheckRequest {
                    service: "dpail.v1.Learner".into(),
                })
                .await
                .unwrap()
                .into_inner();
            if r.status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32 {
                break;
            }
            assert!(start.elapsed() < Duration::from_secs(30), "never SERVING");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        use tonic_reflection::pb::v1::{
            ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
            server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
        };
        let mut refl = ServerReflectionClient::new(channel.clone());
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut resp = refl
            .server_reflection_info(tokio_stream::iter([req]))
            .await
            .unwrap()
            .into_inner();
        let Some(MessageResponse::ListServicesResponse(list)) =
            resp.message().await.unwrap().unwrap().message_response
        else {
            panic!("no service list");
        };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        assert!(names.contains(&"dpail.v1.Learner".to_string()), "{names:?}");
        assert!(
            names.contains(&"grpc.health.v1.Health".to_string()),
            "{names:?}"
        );

        let mut client = LearnerClient::new(channel);
        let wrong_env = client
            .register(proto::RegisterRequest {
                env: "halfcheetah-v3".into(),
                obs_dim: 17,
                act_dim: 6,
                transport: "grpc".into(),
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(wrong_env.code(), tonic::Code::FailedPrecondition);
        let reg = client
            .register(maze_registration(None))
            .await
            .unwrap()
            .into_inner();
        let id = reg.actor_id;
        let mut nan = sub(id, 0, 16);
        nan.states[5] = f32::NAN;
        let mut dims = sub(id, 0, 16);
        dims.obs_dim = 3;
        // A terminal end inside a piece, not at an episode start or the end.
        let mut ends = sub(id, 0, 16);
        ends.terminal_ends = vec![5];
        // Episode codes for a policy that has none.
        let mut codes = sub(id, 0, 16);
        codes.episode_codes = vec![0];
        let cases = [
            (nan, tonic::Code::InvalidArgument, "non_finite"),
            (ends, tonic::Code::InvalidArgument, "bad_boundaries"),
            (codes, tonic::Code::InvalidArgument, "bad_codes"),
            (dims, tonic::Code::InvalidArgument, "wrong_dimensions"),
            (
                sub(id, 99, 16),
                tonic::Code::InvalidArgument,
                "unknown_version",
            ),
            (
                sub(999, 0, 16),
                tonic::Code::FailedPrecondition,
                "unknown_actor",
            ),
            (sub(id, 0, 1_000_000), tonic::Code::OutOfRange, "oversized"),
        ];
        for (msg, code, reason) in cases {
            let st = push_one(&mut client, msg).await.expect("refused");
            assert_eq!(st.code(), code, "{reason}: {st:?}");
            assert!(st.message().contains(reason), "{reason}: {}", st.message());
        }
        // A good one on a fresh stream is still taken.
        assert!(push_one(&mut client, sub(id, 0, 16)).await.is_none());

        // Over shared memory a bad sample is dropped and counted.
        let cfg =
            dpail_config::RunConfig::load(Path::new(CONFIG), &args_without_flags(&args)).unwrap();
        let end =
            dpail_transport::shm::ShmActorEnd::open(&reg.shm_prefix, &cfg.shm_limits()).unwrap();
        let mut bad: dpail_transport::Subtrajectory = sub(id, 0, 16).into();
        bad.actions[3] = f32::INFINITY;
        end.send(&bad).unwrap();
        // Keep the publisher alive until the learner has read it.
        let s = wait_until(&addr, "the shared-memory refusal", |s| {
            s["rejected"]["non_finite"] == 2
        });
        drop(end);
        assert_eq!(s["rejected"]["wrong_dimensions"], 1, "{s}");
        assert_eq!(s["rejected"]["bad_boundaries"], 1);
        assert_eq!(s["rejected"]["bad_codes"], 1);
        assert_eq!(s["rejected"]["unknown_version"], 1);
        assert_eq!(s["rejected"]["unknown_actor"], 1);
        assert_eq!(s["rejected"]["oversized"], 1);
        assert_eq!(s["transitions_total"], 16, "only the good one counts: {s}");
    });
    // The learner kept serving: a real actor finishes the run.
    let a = actor(&addr, 0, &args).wait_with_output().unwrap();
    assert!(a.status.success());
    let out = l.wait_with_output().unwrap();
    assert!(out.status.success());
    assert_eq!(last_json_line(&out.stdout)["iteration"], 2);
}

fn args_without_flags(args: &[String]) -> Vec<String> {
    args.iter().filter(|a| *a != "--set").cloned().collect()
}

/// A learner given a token: calls without it or with another are refused with UNAUTHENTICATED
/// and counted, health stays open for probes, `dpail status` with the token reads the run, an
/// actor without the token is refused at once, and actors with it train the run to its end.
#[test]
fn a_learner_with_a_token_refuses_and_counts_calls_without_it_while_actors_train() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, "tok-3f9a1c\n").unwrap();
    let wrong_file = dir.path().join("wrong");
    std::fs::write(&wrong_file, "tok-3f9a1d\n").unwrap();
    let token_args = |f: &Path| vec!["--token-file".to_string(), f.display().to_string()];
    let args = tiny("grpc", 2, 1000);
    let with_token: Vec<String> = args
        .iter()
        .cloned()
        .chain(token_args(&token_file))
        .collect();
    let mut l = learner(&run_dir, &with_token);
    let addr = wait_for_learner(&run_dir, &mut l);
    let rt = tokio::runtime::Runtime::new().unwrap();
    rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        // Health needs no token.
        let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
        health
            .check(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await
            .unwrap();
        let mut bare = LearnerClient::new(channel.clone());
        let none = bare.status(proto::StatusRequest {}).await.unwrap_err();
        assert_eq!(none.code(), tonic::Code::Unauthenticated, "{none:?}");
        let reg = bare.register(maze_registration(None)).await.unwrap_err();
        assert_eq!(reg.code(), tonic::Code::Unauthenticated);
        let wrong = dpail_transport::auth::Token::from_file(&wrong_file).unwrap();
        let mut imposter = dpail_transport::auth::learner_client(channel, Some(&wrong));
        let st = imposter.status(proto::StatusRequest {}).await.unwrap_err();
        assert_eq!(st.code(), tonic::Code::Unauthenticated);
        assert!(st.message().contains("wrong bearer token"), "{st:?}");
    });
    // `dpail status` without the token fails and says why; with it, it reads the count.
    let refused = dpail()
        .args(["status", "--json", "--addr", &addr])
        .env_remove("DPAIL_TOKEN")
        .output()
        .unwrap();
    assert!(!refused.status.success());
    assert!(
        String::from_utf8_lossy(&refused.stderr).contains("bearer token"),
        "{}",
        String::from_utf8_lossy(&refused.stderr)
    );
    let s: Value = serde_json::from_slice(
        &dpail()
            .args(["status", "--json", "--addr", &addr])
            .args(token_args(&token_file))
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    assert_eq!(s["unauthenticated_calls"], 4, "{s}");
    // An actor with the wrong token is refused for good (it does not retry for ever).
    let bad_actor = actor(
        &addr,
        1,
        &args
            .iter()
            .cloned()
            .chain(token_args(&wrong_file))
            .collect::<Vec<_>>(),
    )
    .wait_with_output()
    .unwrap();
    assert!(!bad_actor.status.success());
    // The token through the environment, as `dpail train` children inherit it.
    let good = dpail()
        .args([
            "actor",
            "--config",
            CONFIG,
            "--learner",
            &addr,
            "--slot",
            "0",
        ])
        .args(&args)
        .env("DPAIL_TOKEN", "tok-3f9a1c")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
        .wait_with_output()
        .unwrap();
    assert!(good.status.success());
    let out = l.wait_with_output().unwrap();
    assert!(out.status.success());
    assert_eq!(last_json_line(&out.stdout)["iteration"], 2);
}

/// The learner assigns slots: an actor asking for none gets the lowest free one, a slot a live
/// actor holds is refused (RESOURCE_EXHAUSTED, naming the holder), and it comes free when the
/// holder's watch stream ends; an actor started without `--slot` then trains the run.
#[test]
fn a_slot_held_by_a_live_actor_is_refused_and_free_slots_are_given() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let args = tiny("grpc", 1, 500);
    let with_metrics: Vec<String> = args
        .iter()
        .cloned()
        .chain(["--metrics-listen".into(), "127.0.0.1:0".into()])
        .collect();
    let mut l = learner(&run_dir, &with_metrics);
    let addr = wait_for_learner(&run_dir, &mut l);
    let learner_json: Value =
        serde_json::from_str(&std::fs::read_to_string(run_dir.join("learner.json")).unwrap())
            .unwrap();
    let metrics_addr = learner_json["metrics_listen"].as_str().unwrap().to_string();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let first = rt.block_on(async {
        let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut client = LearnerClient::new(channel);
        let a = client
            .register(maze_registration(None))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(a.slot, 0);
        // Actor a watches, so it holds slot 0 for as long as the stream is open.
        let watch = client
            .watch(proto::WatchRequest {
                actor_id: a.actor_id,
                have_version: None,
                snapshots: false,
            })
            .await
            .unwrap()
            .into_inner();
        let held = client
            .register(maze_registration(Some(0)))
            .await
            .unwrap_err();
        assert_eq!(held.code(), tonic::Code::ResourceExhausted, "{held:?}");
        assert!(
            held.message()
                .contains(&format!("held by live actor {}", a.actor_id)),
            "{}",
            held.message()
        );
        let b = client
            .register(maze_registration(None))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(b.slot, 1, "the lowest slot no live actor holds");
        // Prometheus sees both slot holders.
        let m = scrape(&metrics_addr);
        assert_eq!(m["dpail_learner_actors_connected"], 2.0, "{m:?}");
        assert_eq!(m["dpail_learner_iteration"], 0.0);
        drop(watch);
        a.actor_id
    });
    wait_until(&addr, "actor a's slot to come free", |s| {
        s["actors"]
            .as_array()
            .unwrap()
            .iter()
            .any(|x| x["actor_id"] == first && x["live"] == false)
    });
    // This actor serves its own metrics, and stays up once the run is over so that its final
    // figures can be read.
    let mut child = dpail()
        .args(["actor", "--config", CONFIG, "--learner", &addr])
        .args(["--metrics-listen", "127.0.0.1:0", "--idle-when-finished"])
        .args(&args)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let actor_metrics = logged_metrics_addr(child.stderr.take().unwrap());
    let pid = child.id();
    let mut child = Reaped(Some(child));
    let s = wait_until(&addr, "the actor without --slot", |s| {
        s["actors"]
            .as_array()
            .unwrap()
            .iter()
            .any(|x| x["pid"] == pid)
    });
    let mine = s["actors"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["pid"] == pid)
        .unwrap()
        .clone();
    assert_eq!(mine["slot"], 0, "slot 0 came free: {s}");
    wait_until(&addr, "the run's end", |s| s["phase"] == "finished");
    let start = Instant::now();
    let am = loop {
        let am = scrape(&actor_metrics);
        if am["dpail_actor_finished"] == 1.0 {
            break am;
        }
        assert!(start.elapsed() < Duration::from_secs(20), "{am:?}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(am["dpail_actor_transitions_sent_total"] >= 500.0, "{am:?}");
    assert!(am["dpail_actor_env_steps_total"] >= am["dpail_actor_transitions_sent_total"]);
    assert!(am["dpail_actor_windows_sampled_total"] > 0.0, "{am:?}");
    assert!(am["dpail_actor_env_steps_per_second"] > 0.0, "{am:?}");
    assert!(
        am["dpail_actor_windows_per_sampling_second"] > 0.0,
        "{am:?}"
    );
    // Version 0 rolled out, then the final version 1 loaded as the run ended.
    assert_eq!(am["dpail_actor_snapshot_version"], 1.0, "{am:?}");
    assert_eq!(am["dpail_actor_snapshots_total"], 2.0, "{am:?}");
    assert_eq!(am["dpail_actor_connections_total"], 1.0, "{am:?}");
    signal(pid, "-TERM");
    let child = child.0.take().unwrap();
    assert!(child.wait_with_output().unwrap().status.success());
    // The finished run, as scraped while the learner lingers.
    let m = scrape(&metrics_addr);
    assert_eq!(m["dpail_learner_iteration"], 1.0, "{m:?}");
    assert!(
        m["dpail_learner_transitions_accepted_total"] >= 500.0,
        "{m:?}"
    );
    assert_eq!(m["dpail_learner_phase"], 4.0, "finished");
    assert!(m["dpail_learner_updates_per_second"] > 0.0);
    let out = l.wait_with_output().unwrap();
    assert!(out.status.success());
    assert_eq!(last_json_line(&out.stdout)["iteration"], 1);
}

/// The address an actor logs for its metrics port (`--metrics-listen 127.0.0.1:0`), read from
/// its stderr; the rest of the log is drained in the background.
fn logged_metrics_addr(stderr: std::process::ChildStderr) -> String {
    use std::io::BufRead;
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            if let Some(i) = line
                .contains("metrics served at /metrics")
                .then(|| line.find("127.0.0.1:"))
                .flatten()
            {
                let port: String = line[i + 10..]
                    .chars()
                    .take_while(char::is_ascii_digit)
                    .collect();
                let _ = tx.send(format!("127.0.0.1:{port}"));
            }
        }
    });
    rx.recv_timeout(Duration::from_secs(60))
        .expect("the actor logs its metrics address")
}

/// One `GET /metrics` over plain HTTP/1.1; every sample line must parse as
/// `name{labels} value`. Returns the samples by name with their labels.
fn scrape(addr: &str) -> std::collections::BTreeMap<String, f64> {
    use std::io::{Read, Write};
    let mut conn = std::net::TcpStream::connect(addr).unwrap();
    write!(
        conn,
        "GET /metrics HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut text = String::new();
    conn.read_to_string(&mut text).unwrap();
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(
        head.to_lowercase()
            .contains("content-type: text/plain; version=0.0.4"),
        "{head}"
    );
    body.lines()
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (name, value) = l
                .rsplit_once(' ')
                .unwrap_or_else(|| panic!("bad line {l:?}"));
            let v: f64 = value
                .parse()
                .unwrap_or_else(|_| panic!("bad value in {l:?}"));
            (name.to_string(), v)
        })
        .collect()
}

/// A self-signed certificate for the loopback names, as PEM files (cert, key) in `dir`.
fn self_signed(dir: &Path, name: &str) -> (std::path::PathBuf, std::path::PathBuf) {
    let c =
        rcgen::generate_simple_self_signed(vec!["localhost".into(), "127.0.0.1".into()]).unwrap();
    let (cert, key) = (
        dir.join(format!("{name}.pem")),
        dir.join(format!("{name}.key")),
    );
    std::fs::write(&cert, c.cert.pem()).unwrap();
    std::fs::write(&key, c.signing_key.serialize_pem()).unwrap();
    (cert, key)
}

/// A learner serving TLS with a token: plaintext clients and clients trusting another CA are
/// refused, a client with the CA and the token reads the status, an actor with both trains the
/// run; serving other hosts in plaintext is refused before anything starts.
#[test]
fn a_tls_learner_refuses_plaintext_and_other_cas_and_trains_with_its_own() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let (cert, key) = self_signed(dir.path(), "learner");
    let (other_ca, _) = self_signed(dir.path(), "other");
    let token = dir.path().join("token");
    std::fs::write(&token, "tls-test-token").unwrap();
    let s = |p: &Path| p.display().to_string();
    let secure: Vec<String> = vec![
        "--tls-cert".into(),
        s(&cert),
        "--tls-key".into(),
        s(&key),
        "--token-file".into(),
        s(&token),
    ];
    // Other hosts in plaintext: refused at once, with the reason.
    let plain_remote = dpail()
        .args([
            "learner",
            "--config",
            CONFIG,
            "--listen",
            "0.0.0.0:0",
            "--allow-remote",
        ])
        .arg("--run-dir")
        .arg(dir.path().join("never"))
        .args(["--token-file", &s(&token)])
        .output()
        .unwrap();
    assert!(!plain_remote.status.success());
    assert!(String::from_utf8_lossy(&plain_remote.stderr).contains("plaintext"));

    let args = tiny("grpc", 1, 500);
    // As the Kubernetes manifests start it: health alone, plaintext, on a probe port, and a
    // resume only if the run folder has a checkpoint (it has none yet).
    let probe = ["--health-listen", "127.0.0.1:0", "--resume-if-present"].map(String::from);
    let mut l = learner(
        &run_dir,
        &[args.clone(), secure.clone(), probe.to_vec()].concat(),
    );
    let addr = wait_for_learner(&run_dir, &mut l);
    let record = || -> Value {
        serde_json::from_slice(&std::fs::read(run_dir.join("learner.json")).unwrap()).unwrap()
    };
    assert_eq!(record()["resumed"], false);
    let health_addr = record()["health_listen"].as_str().unwrap().to_string();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let check = |service: &str| {
        rt.block_on(async {
            let channel = tonic::transport::Endpoint::from_shared(format!("http://{health_addr}"))
                .unwrap()
                .connect()
                .await
                .unwrap();
            let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
            health
                .check(tonic_health::pb::HealthCheckRequest {
                    service: service.into(),
                })
                .await
                .map(|r| r.into_inner().status)
        })
    };
    let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
    assert_eq!(check("liveness").unwrap(), serving, "alive while it serves");
    assert!(
        check("dpail.v1.Learner").is_ok(),
        "the probe port needs no token"
    );
    let status = |extra: &[String]| {
        dpail()
            .args(["status", "--json", "--addr", &addr])
            .args(extra)
            .env_remove("DPAIL_TOKEN")
            .output()
            .unwrap()
    };
    let with_token = vec!["--token-file".to_string(), s(&token)];
    let plaintext = status(&with_token);
    assert!(
        !plaintext.status.success(),
        "plaintext to a TLS learner at {addr}: {:?} {} {}",
        plaintext.status,
        String::from_utf8_lossy(&plaintext.stdout),
        String::from_utf8_lossy(&plaintext.stderr)
    );
    let wrong_ca = status(&[with_token.clone(), vec!["--tls-ca".into(), s(&other_ca)]].concat());
    assert!(
        !wrong_ca.status.success(),
        "a CA that did not sign the learner's certificate"
    );
    let why = String::from_utf8_lossy(&wrong_ca.stderr).to_lowercase();
    assert!(why.contains("certificate"), "{why}");
    let trusted = vec!["--tls-ca".to_string(), s(&cert)];
    let good = status(&[with_token.clone(), trusted.clone()].concat());
    assert!(
        good.status.success(),
        "{}",
        String::from_utf8_lossy(&good.stderr)
    );
    let v: Value = serde_json::from_slice(&good.stdout).unwrap();
    assert_eq!(v["env"], "maze2d-medium-v1");
    // The TLS handshakes that failed never reached the token check; only the plaintext one
    // failed before it too (an HTTP/2 preface the TLS server cannot read).
    assert_eq!(v["unauthenticated_calls"], 0, "{v}");
    let a = dpail()
        .args(["actor", "--config", CONFIG, "--learner", &addr])
        .args(&args)
        .args(&with_token)
        .args(&trusted)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .output()
        .unwrap();
    assert!(a.status.success());
    let out = l.wait_with_output().unwrap();
    assert!(out.status.success());
    assert_eq!(last_json_line(&out.stdout)["iteration"], 1);
    // Started again the same way, the learner finds the checkpoint and resumes from it: the
    // run is already at its end.
    let mut again = learner(&run_dir, &[args, secure, probe.to_vec()].concat());
    let _ = wait_for_learner(&run_dir, &mut again);
    let out = again.wait_with_output().unwrap();
    assert!(out.status.success());
    assert_eq!(record()["resumed"], true);
    assert_eq!(last_json_line(&out.stdout)["iteration"], 1);
}

/// The learner's peak resident memory so far, in KiB (VmHWM of /proc/PID/status).
fn peak_rss_kib(pid: u32) -> u64 {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap()
}

/// `dpail bench flood` against the learner at `addr` over `transport` with `flags`, on the
/// run's config overrides `args`; its JSON line.
fn bench_flood(addr: &str, transport: &str, flags: &[&str], args: &[String]) -> Value {
    let out = run_ok(
        dpail()
            .args(["bench", "flood", "--addr", addr, "--config", CONFIG])
            .args(["--transport", transport])
            .args(flags)
            .args(args),
    );
    last_json_line(out.as_bytes())
}

/// Floods of hostile messages over both transports (`dpail bench flood`: NaN, wrong sizes,
/// unknown and stale versions, unknown actors, too long, bad boundaries, empty, and over gRPC
/// past the message limit) while two honest actors train: none reaches a batch (the honest
/// actors' accounting is exact), each is counted under its own reason, the run completes, and
/// the learner's memory stays bounded. The long form is in docs/results.md#floods.
#[test]
fn floods_of_hostile_messages_are_refused_by_reason_while_honest_actors_train() {
    // DPAIL_FLOOD_SCALE=N: N times the messages and the iterations (the long form).
    let scale: u64 = std::env::var("DPAIL_FLOOD_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1)
        .max(1);
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let iterations = 3 * scale;
    let args = tiny("shm", iterations, 20_000);
    let mut l = learner(&run_dir, &args);
    let addr = wait_for_learner(&run_dir, &mut l);
    let actors: Vec<Child> = (0..2).map(|i| actor(&addr, i, &args)).collect();
    // Past the first snapshot, so that version 0 is stale and the flood sends that kind too.
    wait_until(&addr, "the second iteration's collection", |s| {
        s["phase"] == "collecting"
            && s["snapshot_version"].as_u64() >= Some(1)
            && s["transitions_this_iteration"].as_u64() > Some(0)
    });
    // The honest actors' rate (transitions taken per second, collection and updates
    // together) over a stretch of the run, before and during the floods.
    let taken = |addr: &str| {
        (
            Instant::now(),
            status(addr)["transitions_total"].as_u64().unwrap(),
        )
    };
    let rate = |(t0, n0): (Instant, u64), (t1, n1): (Instant, u64)| {
        (n1 - n0) as f64 / (t1 - t0).as_secs_f64()
    };
    let quiet = (scale > 1).then(|| {
        let a = taken(&addr);
        std::thread::sleep(Duration::from_secs(20));
        rate(a, taken(&addr))
    });
    let before = peak_rss_kib(l.id());
    let flood_start = taken(&addr);
    let mut sent: std::collections::BTreeMap<String, u64> = Default::default();
    let (grpc, shm) = (700 * scale, 1400 * scale);
    for (transport, messages) in [("grpc", grpc), ("shm", shm)] {
        let n = messages.to_string();
        let r = bench_flood(
            &addr,
            transport,
            &["--messages", &n, "--oversized", "2"],
            &args,
        );
        eprintln!("flood: {r}");
        let kinds = r["sent"].as_object().unwrap();
        assert!(kinds.contains_key("stale_version"), "{r}");
        if transport == "grpc" {
            // Over gRPC each refusal comes back to the sender under its own reason.
            assert_eq!(r["answered"], r["sent"], "{r}");
            assert_eq!(kinds["oversized"], 2);
        }
        for (kind, n) in kinds {
            *sent.entry(kind.clone()).or_default() += n.as_u64().unwrap();
        }
    }
    let flooded = rate(flood_start, taken(&addr));
    eprintln!(
        "honest transitions/s: {quiet:?} before the floods, {flooded:.0} during them; learner peak RSS {before} KiB before"
    );
    assert_eq!(sent.values().sum::<u64>(), grpc + 2 + shm);
    let reports: Vec<(u32, Value)> = actors
        .into_iter()
        .map(|a| {
            let pid = a.id();
            let out = a.wait_with_output().unwrap();
            assert!(out.status.success(), "an honest actor failed");
            (pid, last_json_line(&out.stdout))
        })
        .collect();
    let s = wait_until(&addr, "the shared-memory refusals counted", |s| {
        s["phase"] == "finished"
            && s["rejected"].as_object().is_some_and(|r| {
                r.values().filter_map(Value::as_u64).sum::<u64>() >= grpc + 2 + shm
            })
    });
    let rejected: std::collections::BTreeMap<String, u64> = s["rejected"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.as_u64().unwrap()))
        .collect();
    assert_eq!(
        rejected, sent,
        "refusals by reason vs what the floods sent: {s}"
    );
    // Nothing of the floods reached a batch: what the learner took is the honest actors' own.
    let mut total = 0;
    for (pid, report) in &reports {
        let a = s["actors"]
            .as_array()
            .unwrap()
            .iter()
            .find(|a| a["pid"].as_u64() == Some(*pid as u64))
            .unwrap_or_else(|| panic!("actor {pid} not in status {s}"));
        let took = a["transitions"].as_u64().unwrap();
        total += took;
        assert_eq!(
            took + a["surplus_transitions"].as_u64().unwrap()
                + a["stale_transitions"].as_u64().unwrap(),
            report["transitions_sent"].as_u64().unwrap(),
            "actor {pid}: {s} vs {report}"
        );
    }
    assert_eq!(s["transitions_total"].as_u64().unwrap(), total, "{s}");
    // The oversized messages (each 8 × the longest allowed) are refused before they are held.
    let after = peak_rss_kib(l.id());
    eprintln!("learner peak RSS {after} KiB after the floods");
    assert!(
        after < before + 256 * 1024,
        "the learner's peak memory grew from {before} KiB to {after} KiB"
    );
    let out = l.wait_with_output().unwrap();
    assert!(out.status.success());
    assert_eq!(last_json_line(&out.stdout)["completed"], true);
    assert_eq!(
        metrics_versions(&run_dir),
        (1..=iterations).collect::<Vec<_>>()
    );
}

/// Whether process `pid` is gone (exited, or a zombie no one has reaped yet).
fn gone(pid: u64) -> bool {
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .map(|s| {
            s.rsplit(')')
                .next()
                .unwrap_or("")
                .trim_start()
                .starts_with('Z')
        })
        .unwrap_or(true)
}

/// Waits up to 20 s for every process in `pids` to be gone; whether they all went.
fn all_gone(pids: &[u64]) -> bool {
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(20) {
        if pids.iter().all(|&p| gone(p)) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    false
}

/// The learner's pid as its learner.json names it.
fn learner_pid(run_dir: &Path) -> u64 {
    let text = std::fs::read_to_string(run_dir.join("learner.json")).unwrap();
    serde_json::from_str::<Value>(&text).unwrap()["pid"]
        .as_u64()
        .unwrap()
}

/// `dpail train` killed outright (SIGKILL: no chance to stop its children) takes its learner
/// and actors with it (they get SIGTERM from the kernel, so the learner checkpoints), and
/// `--resume` finishes the run; before, they went on running against the run folder.
#[test]
fn a_supervisor_killed_outright_leaves_no_process_behind() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut t = train(&run_dir, &tiny("shm", 3, 4000));
    let addr = wait_for_learner(&run_dir, &mut t);
    // Past the first checkpoint, mid-collection with both actors.
    let s = wait_until(&addr, "both actors in the second iteration", |s| {
        s["iteration"].as_u64() >= Some(1)
            && s["phase"] == "collecting"
            && s["actors"].as_array().is_some_and(|a| a.len() == 2)
    });
    let mut pids: Vec<u64> = s["actors"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|a| a["pid"].as_u64())
        .collect();
    pids.push(learner_pid(&run_dir));
    assert_eq!(pids.len(), 3, "{s}");
    signal(t.id(), "-KILL");
    let _ = t.wait();
    assert!(all_gone(&pids), "left behind: {pids:?}");
    let summary = resume(&run_dir);
    assert_eq!(summary["completed"], true, "{summary}");
    assert_eq!(metrics_versions(&run_dir), vec![1, 2, 3]);
}

/// What one chaos run injected and what it ended with.
#[derive(Debug, Default)]
struct Chaos {
    actor_kills: u32,
    actor_freezes: u32,
    learner_kills: u32,
    corrupted: u32,
    /// Launches that ended because a lockstep slot used up its restarts.
    slots_given_up: u32,
    launches: u32,
    summary: Value,
}

/// `dpail train` of `args` into `run_dir` under faults until it completes: every 0.1–0.4 s a
/// random live actor is SIGKILLed (`dpail train` restarts it) or, once, frozen with SIGSTOP for
/// a second and let go; at each of `learner_kills` points (spread over the iterations) the
/// learner is SIGKILLed and the run resumed with `--resume`, and before the second resume the
/// newest checkpoint is damaged: the resume must refuse it, naming it, and the run goes on
/// from the one before once the damaged file is moved aside.
fn chaos(run_dir: &Path, args: &[String], iterations: u64, learner_kills: u32, seed: u64) -> Chaos {
    use rand::{Rng, SeedableRng};
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut c = Chaos::default();
    let mut t = train(run_dir, args);
    loop {
        c.launches += 1;
        let addr = wait_for_learner(run_dir, &mut t);
        let lpid = learner_pid(run_dir);
        // The iteration at which to kill the learner in this launch, if any are left.
        let kill_at = (c.learner_kills < learner_kills).then(|| {
            1 + (c.learner_kills as u64 + 1) * (iterations - 1) / (learner_kills as u64 + 1)
        });
        let status = loop {
            if let Some(st) = t.try_wait().unwrap() {
                break st;
            }
            std::thread::sleep(Duration::from_millis(rng.random_range(100..400)));
            let Ok(out) = dpail().args(["status", "--json", "--addr", &addr]).output() else {
                continue;
            };
            let Ok(s) = serde_json::from_slice::<Value>(&out.stdout) else {
                continue;
            };
            let iteration = s["iteration"].as_u64().unwrap_or(0);
            if kill_at.is_some_and(|k| iteration >= k) && !gone(lpid) {
                signal(lpid, "-KILL");
                c.learner_kills += 1;
                continue;
            }
            let live: Vec<u64> = s["actors"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter(|a| a["live"] == true)
                        .filter_map(|a| a["pid"].as_u64())
                        .filter(|&p| !gone(p))
                        .collect()
                })
                .unwrap_or_default();
            if live.is_empty() || s["phase"] != "collecting" {
                continue;
            }
            let pid = live[rng.random_range(0..live.len())];
            if c.actor_freezes == 0 && iteration >= 1 {
                signal(pid, "-STOP");
                std::thread::sleep(Duration::from_secs(1));
                signal(pid, "-CONT");
                c.actor_freezes += 1;
            } else if std::process::Command::new("kill")
                .args(["-KILL", &pid.to_string()])
                .status()
                .is_ok_and(|st| st.success())
            {
                c.actor_kills += 1;
            }
        };
        let out = t.wait_with_output().unwrap();
        if status.success() {
            c.summary = last_json_line(&out.stdout);
            return c;
        }
        // A launch ends early for one of two reasons, each resumed: the learner was killed,
        // or a lockstep slot used up its restarts (the run stops with its checkpoint kept).
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("no iteration can end without it") {
            c.slots_given_up += 1;
        } else {
            assert!(
                err.contains("the learner failed") && gone(lpid),
                "a launch failed for another reason: {err}"
            );
        }
        assert!(all_gone(&[lpid]), "the killed learner is still there");
        if c.learner_kills == 2 && c.corrupted == 0 {
            let newest = dpail_learner::Checkpoint::files(&run_dir.join("checkpoints"))
                .unwrap()
                .pop()
                .expect("a checkpoint to damage");
            let mut bytes = std::fs::read(&newest).unwrap();
            let mid = bytes.len() / 2;
            bytes[mid] ^= 0xff;
            std::fs::write(&newest, &bytes).unwrap();
            let log = run_dir.join("logs/learner.log");
            let before = std::fs::read(&log).map_or(0, |b| b.len());
            let out = resume_command(run_dir).output().unwrap();
            // The learner's own error: what this launch added to its log.
            let log = std::fs::read(&log).unwrap();
            let err = String::from_utf8_lossy(&log[before..]);
            let name = newest.file_name().unwrap().to_string_lossy();
            assert!(
                !out.status.success(),
                "a damaged checkpoint was resumed from"
            );
            assert!(err.contains(&*name), "the refusal names no file: {err}");
            std::fs::rename(&newest, newest.with_extension("damaged")).unwrap();
            c.corrupted += 1;
        }
        // The dead learner's learner.json would name its address until the resume's learner
        // writes its own.
        let _ = std::fs::remove_file(run_dir.join("learner.json"));
        t = resume_command(run_dir)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
    }
}

/// The chaos run, short form (docs/results.md#chaos for the long one, `DPAIL_CHAOS_SCALE=N`
/// multiplying its iterations and learner kills): on each transport, a lockstep run under
/// actor kills, a freeze, learner kills with resumes and a damaged checkpoint ends at the
/// iteration and snapshot version of an uninterrupted run from the same seed, every
/// iteration holding exactly its lockstep share from every slot.
#[test]
fn a_run_under_many_faults_ends_where_an_uninterrupted_one_does() {
    let scale: u64 = std::env::var("DPAIL_CHAOS_SCALE")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1)
        .max(1);
    let dir = tempfile::tempdir().unwrap();
    for (k, transport) in ["shm", "grpc"].into_iter().enumerate() {
        let iterations = 6 * scale;
        let args = tiny(transport, iterations, 12_000);
        let whole = dir.path().join(format!("{transport}-whole"));
        let reference = finished(train(&whole, &args));
        let run = dir.path().join(format!("{transport}-chaos"));
        let started = Instant::now();
        let c = chaos(&run, &args, iterations, 2 * scale as u32, k as u64);
        eprintln!(
            "chaos {transport}: {} iterations in {:.0} s, {} actor kills, {} freezes, {} learner \
             kills, {} damaged checkpoints, {} launches ({} ended by a slot past its restarts), {} \
             actor restarts in the last launch",
            iterations,
            started.elapsed().as_secs_f64(),
            c.actor_kills,
            c.actor_freezes,
            c.learner_kills,
            c.corrupted,
            c.launches,
            c.slots_given_up,
            c.summary["actor_restarts"]
        );
        assert_eq!(c.summary["completed"], true, "{transport}: {c:?}");
        assert_eq!(
            (&c.summary["iteration"], &c.summary["version"]),
            (&reference["iteration"], &reference["version"]),
            "{transport}: {c:?} vs {reference}"
        );
        assert!(
            c.learner_kills >= 2 && c.corrupted == 1,
            "{transport}: {c:?}"
        );
        assert_eq!(
            c.launches,
            1 + c.learner_kills + c.slots_given_up,
            "{transport}: {c:?}"
        );
        assert!(c.actor_kills >= 3, "{transport}: too few faults: {c:?}");
        assert_eq!(
            metrics_versions(&run),
            (1..=iterations).collect::<Vec<_>>(),
            "{transport}"
        );
        // A killed actor's part of an iteration is whole messages: its slot's restarted actor
        // sends the rest of the share, so each iteration holds what the uninterrupted run's
        // did, and no more.
        let took =
            |r: &Path| -> Vec<Value> { learning(r).into_iter().map(|l| l[1].clone()).collect() };
        assert_eq!(took(&run), took(&whole), "{transport}");
    }
}

/// 32 synthetic actors on each transport (`dpail bench flood --synthetic 32`) send valid
/// subtrajectories as fast as their links take them to a learner slowed on purpose (400
/// updates an iteration for 5000 transitions): what it cannot use is counted as surplus (or
/// stale, at a version change) in `dpail status` instead of held, every actor's account is
/// exact, and the learner's memory stays bounded.
#[test]
fn thirty_two_actors_flooding_a_slow_learner_are_counted_not_held() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut args = tiny("shm", 1000, 5000);
    args.extend(["--set".into(), "learner.updates_per_iteration=400".into()]);
    let mut l = learner(&run_dir, &args);
    let addr = wait_for_learner(&run_dir, &mut l);
    let before = peak_rss_kib(l.id());
    let mut sent: std::collections::BTreeMap<u64, u64> = Default::default();
    for transport in ["shm", "grpc"] {
        let r = bench_flood(
            &addr,
            transport,
            &["--synthetic", "32", "--seconds", "3", "--len", "32"],
            &args,
        );
        let by_actor = r["transitions_sent"].as_object().unwrap();
        assert_eq!(by_actor.len(), 32, "{r}");
        for (id, n) in by_actor {
            sent.insert(id.parse().unwrap(), n.as_u64().unwrap());
        }
        eprintln!(
            "{transport}: {} transitions/s from 32 actors, learner peak RSS {} KiB",
            r["value"],
            peak_rss_kib(l.id())
        );
    }
    let s = status(&addr);
    let actors = s["actors"].as_array().unwrap();
    assert_eq!(actors.len(), 64, "{s}");
    for a in actors {
        let id = a["actor_id"].as_u64().unwrap();
        let accounted = a["transitions"].as_u64().unwrap()
            + a["surplus_transitions"].as_u64().unwrap()
            + a["stale_transitions"].as_u64().unwrap();
        assert_eq!(Some(&accounted), sent.get(&id), "actor {id}: {a}");
    }
    let surplus = s["surplus_transitions"].as_u64().unwrap();
    let total: u64 = sent.values().sum();
    assert!(
        surplus > total / 2,
        "the excess is not counted as surplus: {s}"
    );
    let rejected = s["rejected"].as_object().unwrap();
    assert!(
        rejected.keys().all(|k| k == "stale_version"),
        "valid messages refused: {s}"
    );
    let after = peak_rss_kib(l.id());
    assert!(
        after < before + 256 * 1024,
        "the learner's peak memory grew from {before} KiB to {after} KiB"
    );
    signal(l.id(), "-TERM");
    assert!(l.wait().unwrap().success());
}

/// ASAF through the same service as DPAIL: its own config keys on top of `tiny`'s.
fn tiny_asaf(iterations: u64, per_iteration: u64) -> Vec<String> {
    let mut args = tiny("shm", iterations, per_iteration);
    for kv in [
        "learner.method=asaf",
        "learner.warm_start_steps=0",
        "asaf.window=8",
        "gaussian.hidden=16",
        "actor.temperature=1",
    ] {
        args.extend(["--set".to_string(), kv.to_string()]);
    }
    args
}

/// ASAF trains through the learner, actors, lockstep and checkpoints that train DPAIL: the
/// actors sample its Gaussian policy (one action per state), the update separates expert from
/// generated windows, two runs from one seed learn the same thing, a stopped run resumes to
/// the end, and `dpail eval` reads its policy and its checkpoints' θ_old as Gaussian.
#[test]
fn asaf_trains_through_the_actors_reproduces_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let runs = two_runs(dir.path(), &tiny_asaf(4, 1000));
    assert_eq!(runs[0].len(), 4);
    for it in &runs[0] {
        // 2 slots × 4 rounds of 4 environments × 32 transitions; each 32-transition piece
        // holds 25 windows of 8 unless an episode ended inside it.
        assert_eq!(it[1], 1024, "{it}");
        let windows = it[2].as_u64().unwrap();
        assert!(windows > 0 && windows <= 32 * 25, "{it}");
        let (loss, l_expert, l_generated) = (
            it[4].as_f64().unwrap(),
            it[5].as_f64().unwrap(),
            it[6].as_f64().unwrap(),
        );
        // Cross-entropy terms: log σ(·) < 0 each, the loss their negated sum.
        assert!(l_expert < 0.0 && l_generated < 0.0, "{it}");
        assert!((loss + l_expert + l_generated).abs() < 1e-9, "{it}");
        assert!(it[9].as_f64().unwrap() > 0.0, "a gradient: {it}");
    }
    // Within an iteration θ moves away from θ_old, so the expert gap ends positive on average.
    assert!(
        runs[0].iter().any(|it| it[7].as_f64().unwrap() > 0.0),
        "{:?}",
        runs[0]
    );
    assert_eq!(runs[0], runs[1], "lockstep ASAF runs reproduce");

    // Updates slow enough (about a second an iteration) for the stop to land mid-run.
    let mut slow = tiny_asaf(6, 1000);
    slow.extend(["--set".into(), "learner.updates_per_iteration=3000".into()]);
    stop_mid_run_and_resume(&dir.path().join("stopped"), &slow, "asaf", 6);

    let run = dir.path().join("a");
    for checkpoint in [None, Some(run.join("checkpoints/iter-000003.ckpt"))] {
        let out_file = run.join("eval-test.json");
        let mut e = dpail();
        e.args(["eval", "--episodes", "2", "--seeds", "1", "--out"])
            .arg(&out_file)
            .arg("--run")
            .arg(&run);
        if let Some(ck) = &checkpoint {
            e.arg("--checkpoint").arg(ck);
        }
        run_ok(&mut e);
        let full: Value = serde_json::from_slice(&std::fs::read(&out_file).unwrap()).unwrap();
        assert_eq!(full["policy_kind"], "gaussian", "{checkpoint:?}");
        assert!(full["score"]["mean"].as_f64().is_some_and(f64::is_finite));
        let version = if checkpoint.is_some() { 3 } else { 4 };
        assert_eq!(full["version"], version, "{checkpoint:?}");
    }
    // A fresh run into a used folder keeps none of the earlier run's metrics lines.
    finished(train(&run, &tiny_asaf(4, 1000)));
    assert_eq!(learning(&run), runs[0]);
}

/// GAIL through the same service: its own config keys on top of `tiny`'s.
fn tiny_gail(iterations: u64, per_iteration: u64) -> Vec<String> {
    let mut args = tiny("shm", iterations, per_iteration);
    for kv in [
        "learner.method=gail",
        "learner.warm_start_steps=0",
        "gail.window=8",
        "gail.discriminator_every=1",
        "gaussian.hidden=16",
        "actor.temperature=1",
    ] {
        args.extend(["--set".to_string(), kv.to_string()]);
    }
    args
}

/// GAIL (PPO on a discriminator's reward) trains through the learner, actors, lockstep and
/// checkpoints: the discriminator's terms are log-likelihoods and move apart, two runs from one
/// seed learn the same thing, and a stopped run resumes from its checkpoint (the critic and the
/// discriminator included) to the end.
#[test]
fn gail_trains_through_the_actors_reproduces_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let runs = two_runs(dir.path(), &tiny_gail(4, 1000));
    assert_eq!(runs[0].len(), 4);
    for it in &runs[0] {
        assert_eq!(it[1], 1024, "{it}");
        let (l_expert, l_generated) = (it[5].as_f64().unwrap(), it[6].as_f64().unwrap());
        // The discriminator's mean log D on expert pairs and log(1 − D) on generated ones.
        assert!(l_expert < 0.0 && l_generated < 0.0, "{it}");
        assert!(it[9].as_f64().unwrap() > 0.0, "a policy gradient: {it}");
    }
    // The discriminator learns to tell them apart: the logits' gap widens.
    let gap = |it: &Value| it[7].as_f64().unwrap() - it[8].as_f64().unwrap();
    assert!(
        gap(&runs[0][3]) > gap(&runs[0][0]),
        "expert − generated logit: {} → {}",
        gap(&runs[0][0]),
        gap(&runs[0][3])
    );
    assert_eq!(runs[0], runs[1], "lockstep GAIL runs reproduce");

    let mut slow = tiny_gail(6, 1000);
    slow.extend(["--set".into(), "learner.updates_per_iteration=2000".into()]);
    stop_mid_run_and_resume(&dir.path().join("stopped"), &slow, "gail", 6);
}

/// DRAIL and DiffAIL (GAIL's loop with a diffusion model as the discriminator) through the
/// same service: each trains with its own discriminator (`dpail status` names the method), its
/// discriminator's terms are log-likelihoods and its fit improves them, two runs from one seed learn the
/// same thing (the diffusion draws follow the seed), and a stopped DRAIL run resumes to the
/// end with its denoiser and random stream.
#[test]
fn drail_and_diffail_train_through_the_actors_reproduce_and_resume() {
    let dir = tempfile::tempdir().unwrap();
    let args = |method: &str, iterations: u64| {
        let mut args = tiny_gail(iterations, 1000);
        for kv in [
            format!("learner.method={method}"),
            "diffusion_discriminator.hidden=16".into(),
            "diffusion_discriminator.layers=2".into(),
            "diffusion_discriminator.steps=10".into(),
            "diffusion_discriminator.reward_draws=2".into(),
            "gail.discriminator_lr=1e-3".into(),
            // Enough discriminator steps for its one-draw logits to part beyond their noise.
            "learner.updates_per_iteration=40".into(),
        ] {
            args.extend(["--set".to_string(), kv]);
        }
        args
    };
    for method in ["drail", "diffail"] {
        let runs = two_runs(&dir.path().join(method), &args(method, 4));
        assert_eq!(runs[0].len(), 4, "{method}");
        for it in &runs[0] {
            let (l_expert, l_generated) = (it[5].as_f64().unwrap(), it[6].as_f64().unwrap());
            assert!(l_expert < 0.0 && l_generated < 0.0, "{method}: {it}");
        }
        // The discriminator's objective, mean log D(expert) + mean log(1 − D(generated)),
        // rises as it is fitted.
        let fit = |it: &Value| it[5].as_f64().unwrap() + it[6].as_f64().unwrap();
        assert!(
            fit(&runs[0][3]) > fit(&runs[0][0]),
            "{method}: the discriminator's log-likelihood {} → {}",
            fit(&runs[0][0]),
            fit(&runs[0][3])
        );
        assert_eq!(runs[0], runs[1], "lockstep {method} runs reproduce");
    }
    let mut slow = args("drail", 6);
    slow.extend(["--set".into(), "learner.updates_per_iteration=2000".into()]);
    stop_mid_run_and_resume(&dir.path().join("stopped"), &slow, "drail", 6);
}

/// InfoGAIL trains through the same service with a code per episode: the actors draw each
/// episode's code and send it with its piece (a random Walker2d falls every few dozen steps,
/// so each 32-transition piece crosses episodes and a code out of place would be refused as
/// `bad_codes`), over shared memory and over gRPC alike (lockstep runs from one seed learn
/// the same thing either way), the posterior's figures are logged, the saved policy keeps
/// its codes (`dpail eval --latent`), and a stopped run resumes with its posterior.
#[test]
fn infogail_trains_through_the_actors_with_each_episodes_code() {
    let dir = tempfile::tempdir().unwrap();
    let config = format!("{}/configs/walker2d-quick.toml", env!("CARGO_MANIFEST_DIR"));
    let info = |transport: &str, iterations: u64| {
        let mut args = tiny_gail(iterations, 1000);
        for kv in [
            &format!("actor.transport={transport}"),
            "learner.method=infogail",
            "gaussian.latent_codes=4",
            "gail.info_weight=0.3",
        ] {
            args.extend(["--set".to_string(), kv.to_string()]);
        }
        args
    };
    let mut figures = Vec::new();
    for transport in ["shm", "grpc"] {
        let run = dir.path().join(transport);
        run_ok(train_command_for(&config, &run, 2).args(info(transport, 3)));
        let lines: Vec<Value> = std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 3, "{transport}");
        for it in &lines {
            assert_eq!(it["rejected"], serde_json::json!({}), "{transport}: {it}");
            assert!(it["terminated_episodes"].as_u64().unwrap() > 10, "{it}");
            let (mi, h) = (
                it["mutual_information"].as_f64().unwrap(),
                it["code_entropy"].as_f64().unwrap(),
            );
            // The bound ln K + mean log Q is at most ln K; the mean posterior's entropy too.
            let ln_k = 4f64.ln();
            assert!(mi.is_finite() && mi <= ln_k + 1e-9, "{it}");
            assert!(h > 0.0 && h <= ln_k + 1e-9, "{it}");
        }
        figures.push(learning(&run));
    }
    assert_eq!(figures[0], figures[1], "shm and gRPC runs learn the same");
    // The saved policy keeps its codes: one code evaluated alone.
    let out = run_ok(
        dpail()
            .args(["eval", "--run"])
            .arg(dir.path().join("shm"))
            .args(["--episodes", "2", "--seeds", "1", "--latent", "3", "--out"])
            .arg(dir.path().join("eval.json")),
    );
    assert!(out.contains("score"), "{out}");
    let eval: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("eval.json")).unwrap())
            .unwrap();
    assert_eq!(eval["latent"]["codes"], 4, "{eval}");
    assert_eq!(eval["latent"]["evaluated"], 3, "{eval}");
    let mut slow = info("shm", 6);
    slow.extend(["--set".into(), "learner.updates_per_iteration=2000".into()]);
    stop_mid_run_and_resume(&dir.path().join("stopped"), &slow, "infogail", 6);
}

/// The actors mark the episodes that end by termination, and the learner counts them
/// (`terminated_episodes` in `metrics.jsonl`) and hands them to GAIL: from a random policy
/// Walker2d falls within a few dozen steps, so every iteration's rollouts hold such ends;
/// HalfCheetah's episodes end only at the time limit, so none of its do.
#[test]
fn the_actors_mark_the_episodes_that_end_by_termination() {
    let dir = tempfile::tempdir().unwrap();
    let terminated = |task: &str| -> Vec<u64> {
        let run = dir.path().join(task);
        let config = format!("{}/configs/{task}-quick.toml", env!("CARGO_MANIFEST_DIR"));
        run_ok(train_command_for(&config, &run, 2).args(tiny_gail(2, 1000)));
        metrics_u64(&run, "terminated_episodes")
    };
    let walker = terminated("walker2d");
    assert_eq!(walker.len(), 2);
    // 1024 transitions of episodes that fall within ~10–60 steps: well over 10 falls each.
    assert!(walker.iter().all(|&n| n > 10), "{walker:?}");
    assert_eq!(terminated("halfcheetah"), vec![0, 0]);
}

/// A Gaussian-policy method's run stopped by SIGTERM after its second iteration, while
/// `dpail status` says what it trains, then resumed to the end (`iterations`) as the same run.
fn stop_mid_run_and_resume(stopped: &Path, args: &[String], method: &str, iterations: u64) {
    let mut t = train(stopped, args);
    let addr = wait_for_learner(stopped, &mut t);
    let s = wait_until(&addr, "iteration 2", |s| s["iteration"].as_u64() >= Some(2));
    assert_eq!(
        (s["method"].as_str(), s["policy_kind"].as_str()),
        (Some(method), Some("gaussian")),
        "{s}"
    );
    let b = terminate(t);
    assert_eq!(b["completed"], false, "the stop came too late: {b}");
    let c = resume(stopped);
    assert_eq!(
        (c["completed"].clone(), c["version"].clone()),
        (true.into(), iterations.into())
    );
    assert_eq!(c["run_id"], b["run_id"]);
}
