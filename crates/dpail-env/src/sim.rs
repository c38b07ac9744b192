//! A thin owner of one MuJoCo model and its data, so the environments share one way of
//! loading, stepping and saving state.

use std::sync::Arc;

use mujoco_rs::prelude::*;
use serde::{Deserialize, Serialize};

use super::EnvError;

/// MuJoCo's integration state (time, qpos, qvel, act, warm-start, controls, …) plus the episode
/// clock: everything a replay needs to continue bit-for-bit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimState {
    pub mujoco: Vec<f64>,
    pub elapsed_steps: usize,
}

const STATE_SPEC: u32 = MjtState::mjSTATE_INTEGRATION as u32;

pub struct RawSim {
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
}

impl RawSim {
    pub fn from_xml(xml: &str) -> Result<Self, EnvError> {
        let model =
            Arc::new(MjModel::from_xml_string(xml).map_err(|e| EnvError::Mujoco(e.to_string()))?);
        let data = MjData::new(model.clone());
        Ok(Self { model, data })
    }

    /// Another simulator of the same model, in the model's initial state (cheap: the compiled
    /// model is shared).
    pub fn fork(&self) -> Self {
        Self {
            model: self.model.clone(),
            data: MjData::new(self.model.clone()),
        }
    }

    pub fn nq(&self) -> usize {
        self.model.ffi().nq as usize
    }
    pub fn nv(&self) -> usize {
        self.model.ffi().nv as usize
    }
    pub fn nu(&self) -> usize {
        self.model.ffi().nu as usize
    }
    pub fn timestep(&self) -> f64 {
        self.model.opt().timestep
    }
    pub fn init_qpos(&self) -> &[f64] {
        self.model.qpos0()
    }
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }
    pub fn qvel_mut(&mut self) -> &mut [f64] {
        self.data.qvel_mut()
    }
    pub fn body_id(&self, name: &str) -> Option<usize> {
        self.model.name_to_id(MjtObjBase::mjOBJ_BODY, name)
    }
    /// Body frame position as MuJoCo last computed it (inside the last `mj_step`, before its
    /// integration: the same stale-by-one-substep value gym reads through `get_body_com`).
    pub fn body_xpos(&self, body: usize) -> [f64; 3] {
        self.data.xpos()[body]
    }
    pub fn cfrc_ext(&self) -> &[[f64; 6]] {
        self.data.cfrc_ext()
    }
    pub fn rne_post_constraint(&mut self) {
        self.data.rne_post_constraint();
    }

    /// Resets to the model's initial state, then writes (qpos, qvel) and recomputes kinematics,
    /// as gym's `set_state` does.
    pub fn set_qpos_qvel(&mut self, qpos: &[f64], qvel: &[f64]) {
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
    }

    /// Sets the controls and advances `frame_skip` MuJoCo steps.
    pub fn step(&mut self, ctrl: &[f64], frame_skip: usize) {
        self.data.ctrl_mut().copy_from_slice(ctrl);
        for _ in 0..frame_skip {
            self.data.step();
        }
    }

    pub fn mujoco_state(&self) -> Vec<f64> {
        self.data.state(STATE_SPEC).into_vec()
    }

    pub fn set_mujoco_state(&mut self, state: &[f64]) -> Result<(), EnvError> {
        let need = self.model.state_size(STATE_SPEC);
        if state.len() != need {
            return Err(EnvError::WrongSize {
                what: "MuJoCo state".into(),
                expected: need,
                got: state.len(),
            });
        }
        if state.iter().any(|v| !v.is_finite()) {
            return Err(EnvError::NonFinite {
                what: "MuJoCo state".into(),
            });
        }
        self.data
            .set_state(state, STATE_SPEC)
            .map_err(|e| EnvError::Mujoco(e.to_string()))?;
        self.data.forward();
        Ok(())
    }
}
