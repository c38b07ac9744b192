//! The supervisor types on real child processes (`sh`), as `dpail train` uses them.

use std::path::Path;
use std::time::{Duration, Instant};

use dpail_launch::{ActorPool, LaunchError, PoolEvent, ProcessSpec, wait_until_serving};

fn sh(name: &str, dir: &Path, script: &str) -> ProcessSpec {
    ProcessSpec::new(name, "/bin/sh", dir.join(format!("{name}.log"))).args(["-c", script])
}

/// Polls until `done` holds for the events seen so far, or 10 s pass.
fn poll_until(pool: &mut ActorPool, mut done: impl FnMut(&[PoolEvent]) -> bool) -> Vec<PoolEvent> {
    let end = Instant::now() + Duration::from_secs(10);
    let mut all = Vec::new();
    while !done(&all) {
        assert!(Instant::now() < end, "timed out; events so far: {all:?}");
        all.extend(pool.poll().expect("poll"));
        std::thread::sleep(Duration::from_millis(10));
    }
    all
}

#[test]
fn a_failing_slot_is_restarted_up_to_its_limit_and_its_log_keeps_every_run() {
    let dir = tempfile::tempdir().unwrap();
    let mut pool = ActorPool::start(
        vec![
            sh("actor-0", dir.path(), "echo run; exit 3"),
            sh("actor-1", dir.path(), "sleep 30"),
        ],
        2,
    )
    .unwrap();
    let events = poll_until(&mut pool, |e| {
        e.iter().any(|e| matches!(e, PoolEvent::GaveUp { .. }))
    });
    let restarts: Vec<u32> = events
        .iter()
        .filter_map(|e| match e {
            PoolEvent::Restarted {
                slot: 0,
                status,
                restarts,
            } => {
                assert_eq!(status.code(), Some(3));
                Some(*restarts)
            }
            _ => None,
        })
        .collect();
    assert_eq!(restarts, [1, 2]);
    assert!(matches!(
        events.last(),
        Some(PoolEvent::GaveUp { slot: 0, .. })
    ));
    assert_eq!(pool.restarts(), 2);
    assert_eq!(pool.live(), 1, "slot 1 still runs");
    let log = std::fs::read_to_string(dir.path().join("actor-0.log")).unwrap();
    assert_eq!(
        log.lines().filter(|l| *l == "run").count(),
        3,
        "first run and two restarts"
    );
    // Slot 1 ignores nothing: SIGTERM ends `sleep` at once.
    let t = Instant::now();
    pool.shutdown(Duration::from_millis(200));
    assert!(t.elapsed() < Duration::from_secs(5));
    assert_eq!(pool.live(), 0);
}

#[test]
fn a_clean_exit_is_not_restarted_and_stop_ends_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let mut pool = ActorPool::start(
        vec![
            sh("actor-0", dir.path(), "exit 0"),
            sh("actor-1", dir.path(), "sleep 0.2; exit 1"),
        ],
        5,
    )
    .unwrap();
    pool.stop();
    let events = poll_until(&mut pool, |e| e.len() == 2);
    assert!(events.contains(&PoolEvent::Finished { slot: 0 }));
    assert!(
        events.iter().any(
            |e| matches!(e, PoolEvent::GaveUp { slot: 1, status } if status.code() == Some(1))
        ),
        "a failure while stopping is not restarted: {events:?}"
    );
    assert_eq!(pool.restarts(), 0);
    assert_eq!(pool.live(), 0);
}

#[test]
fn shutdown_kills_an_actor_that_ignores_sigterm() {
    let dir = tempfile::tempdir().unwrap();
    let mut pool = ActorPool::start(
        vec![sh(
            "actor-0",
            dir.path(),
            "trap '' TERM; echo ready; while :; do sleep 0.05; done",
        )],
        0,
    )
    .unwrap();
    let end = Instant::now() + Duration::from_secs(5);
    while !std::fs::read_to_string(dir.path().join("actor-0.log"))
        .unwrap_or_default()
        .contains("ready")
    {
        assert!(Instant::now() < end, "the actor never started");
        std::thread::sleep(Duration::from_millis(10));
    }
    let pid = pool.pid(0).unwrap();
    let t = Instant::now();
    pool.shutdown(Duration::from_millis(300));
    assert!(t.elapsed() < Duration::from_secs(5));
    assert_eq!(pool.live(), 0);
    // The pid is reaped and gone.
    // SAFETY: kill with signal 0 only asks whether the pid exists.
    let alive = unsafe { libc::kill(pid as i32, 0) } == 0;
    assert!(!alive, "actor {pid} survived the shutdown");
}

#[test]
fn a_program_that_cannot_start_is_named_in_the_error_and_leaves_no_children() {
    let dir = tempfile::tempdir().unwrap();
    let specs = vec![
        sh("actor-0", dir.path(), "sleep 30"),
        ProcessSpec::new(
            "actor-1",
            dir.path().join("no-such-program"),
            dir.path().join("a1.log"),
        ),
    ];
    let err = ActorPool::start(specs, 3)
        .err()
        .expect("the second spawn fails");
    assert!(
        matches!(&err, LaunchError::Spawn { name, .. } if name == "actor-1"),
        "{err}"
    );
    assert!(err.to_string().contains("no-such-program"), "{err}");
    let bad_log = ProcessSpec::new("eval", "/bin/true", dir.path().join("missing/dir/eval.log"));
    assert!(matches!(bad_log.spawn(), Err(LaunchError::Log { .. })));
}

#[test]
fn waiting_for_the_learner_fails_with_its_log_when_it_exits_first() {
    let dir = tempfile::tempdir().unwrap();
    let spec = sh(
        "learner",
        dir.path(),
        "echo 'bad config: iterations = 0' >&2; exit 2",
    );
    let mut child = spec.spawn().unwrap();
    let err =
        wait_until_serving(&spec, &mut child, Duration::from_secs(10), || None::<()>).unwrap_err();
    match &err {
        LaunchError::ExitedEarly {
            status, log_tail, ..
        } => {
            assert_eq!(status.code(), Some(2));
            assert!(log_tail.contains("iterations = 0"), "{log_tail}");
        }
        e => panic!("unexpected {e}"),
    }

    // A learner that serves: the probe's answer comes back.
    let spec = sh("learner", dir.path(), "sleep 30");
    let mut child = spec.spawn().unwrap();
    let mut calls = 0;
    let addr = wait_until_serving(&spec, &mut child, Duration::from_secs(10), || {
        calls += 1;
        (calls == 3).then(|| "127.0.0.1:1234".to_string())
    })
    .unwrap();
    assert_eq!(addr, "127.0.0.1:1234");

    // One that never serves is stopped at the limit.
    let err = wait_until_serving(&spec, &mut child, Duration::from_millis(100), || None::<()>)
        .unwrap_err();
    assert!(matches!(err, LaunchError::NotServing { .. }), "{err}");
    assert!(
        dpail_launch::wait_for_exit(&mut child, Duration::from_secs(5)),
        "SIGTERM was sent"
    );
}

#[test]
fn a_killed_stall_is_restarted_like_a_failure() {
    let dir = tempfile::tempdir().unwrap();
    let mut pool = ActorPool::start(vec![sh("actor-0", dir.path(), "sleep 30")], 1).unwrap();
    let pid = pool.pid(0).unwrap();
    assert_eq!(pool.kill(pid + 100_000), None, "no child has that pid");
    assert_eq!(pool.kill(pid), Some(0));
    let events = poll_until(&mut pool, |e| !e.is_empty());
    assert!(
        matches!(&events[..], [PoolEvent::Restarted { slot: 0, restarts: 1, status }]
            if std::os::unix::process::ExitStatusExt::signal(status) == Some(9)),
        "{events:?}"
    );
    assert_ne!(pool.pid(0), Some(pid), "a new child runs in the slot");
    pool.shutdown(Duration::from_millis(200));
}
