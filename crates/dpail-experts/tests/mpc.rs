//! The MPPI planner on the real simulator: it finds motion where doing nothing finds none, in
//! the direction its mode rewards, reproducibly, and refuses bad settings.

use dpail_env::Env;
use dpail_experts::{Mpc, MpcConfig, MpcError};

fn small() -> MpcConfig {
    MpcConfig {
        horizon: 10,
        samples: 8,
        ..MpcConfig::default()
    }
}

/// Return and x travelled over `steps` steps of HalfCheetah mode `mode` from reset seed 1,
/// with `act` choosing each action.
fn run(mode: usize, steps: usize, mut act: impl FnMut(&dyn Env) -> Vec<f64>) -> (f64, f64) {
    let mut env = dpail_env::make("halfcheetah-v3", Some(mode)).unwrap();
    env.reset(Some(1));
    let (mut ret, mut x) = (0.0, 0.0);
    for _ in 0..steps {
        let a = act(env.as_ref());
        let s = env.step(&a).unwrap();
        ret += s.reward;
        x = s.info.xy[0];
    }
    (ret, x)
}

#[test]
fn mppi_moves_the_cheetah_the_way_its_mode_pays_and_repeats_itself() {
    let (idle, idle_x) = run(0, 40, |_| vec![0.0; 6]);
    let mut forward = Mpc::new("halfcheetah-v3", 0, small()).unwrap();
    forward.reset(1);
    let (ret, x) = run(0, 40, |env| forward.act(&env.state()).unwrap());
    assert!(
        ret > idle + 5.0,
        "MPPI {ret:.2} vs standing still {idle:.2}"
    );
    assert!(x > idle_x + 0.5, "forward: x {x:.2} vs {idle_x:.2}");

    let mut backward = Mpc::new("halfcheetah-v3", 1, small()).unwrap();
    backward.reset(1);
    let (_, back_x) = run(1, 40, |env| backward.act(&env.state()).unwrap());
    assert!(
        back_x < idle_x - 0.5,
        "backward: x {back_x:.2} vs {idle_x:.2}"
    );

    // The same seeds plan the same actions.
    let mut again = Mpc::new("halfcheetah-v3", 0, small()).unwrap();
    again.reset(1);
    assert_eq!(run(0, 40, |env| again.act(&env.state()).unwrap()), (ret, x));
}

/// Capping the progress the planner is paid for slows the cheetah down; the environment's
/// reward, which the episode records, is not capped.
#[test]
fn a_progress_cap_keeps_the_pace_down() {
    let mut free = Mpc::new("halfcheetah-v3", 0, small()).unwrap();
    free.reset(1);
    let (_, x_free) = run(0, 40, |env| free.act(&env.state()).unwrap());
    let capped_cfg = MpcConfig {
        progress_cap: Some(0.2),
        ..small()
    };
    let mut capped = Mpc::new("halfcheetah-v3", 0, capped_cfg).unwrap();
    capped.reset(1);
    let (_, x_capped) = run(0, 40, |env| capped.act(&env.state()).unwrap());
    assert!(
        x_capped < x_free - 0.3,
        "capped at 0.2 m/s: x {x_capped:.2} against {x_free:.2} uncapped"
    );
}

#[test]
fn bad_settings_are_refused_by_name() {
    for (cfg, key) in [
        (
            MpcConfig {
                horizon: 0,
                ..small()
            },
            "horizon",
        ),
        (
            MpcConfig {
                samples: 1,
                ..small()
            },
            "samples",
        ),
        (
            MpcConfig {
                noise_std: -1.0,
                ..small()
            },
            "noise_std",
        ),
        (
            MpcConfig {
                noise_smoothing: 1.0,
                ..small()
            },
            "noise_smoothing",
        ),
        (
            MpcConfig {
                temperature: 0.0,
                ..small()
            },
            "temperature",
        ),
    ] {
        let err = Mpc::new("halfcheetah-v3", 0, cfg).err().expect("refused");
        assert!(
            matches!(err, MpcError::BadConfig { key: k, .. } if k == key),
            "{err}"
        );
    }
    assert!(matches!(
        Mpc::new("nope-v0", 0, small()),
        Err(MpcError::Env(_))
    ));
}
