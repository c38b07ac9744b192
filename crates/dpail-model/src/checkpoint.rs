//! A policy on disk: weights, model config and normaliser in one versioned safetensors file
//! (the weights as burn's burnpack bytes in the `weights` tensor, the rest in the JSON header),
//! written atomically and checked on read.

use std::path::Path;

use burn::module::{Module, ModuleVisitor, Param};
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor};

use super::{DiffusionPolicy, ModelConfig, Normalizer, TemporalUnet};
use crate::gaussian::{GaussianConfig, GaussianMlp, GaussianPolicy};
use crate::kind::{Policy, PolicyKind};
use dpail_io::{Metadata, TensorData, TensorFile, TensorFileError, write_tensor_file};

pub const POLICY_FORMAT: &str = "dpail-policy";
pub const POLICY_VERSION: u64 = 1;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error(transparent)]
    File(#[from] TensorFileError),
    #[error("{path}: {reason}")]
    Invalid { path: String, reason: String },
    #[error("{path}: the file holds a model of another shape: {found}; expected {expected}")]
    ShapeMismatch {
        path: String,
        found: String,
        expected: String,
    },
}

/// The weights of a net as bytes (burnpack), as snapshots travel.
pub fn weights_to_bytes(net: &TemporalUnet) -> Vec<u8> {
    module_to_bytes(net)
}

/// Any module's weights as burnpack bytes.
pub fn module_to_bytes<M: Module>(net: &M) -> Vec<u8> {
    net.clone()
        .into_record()
        .into_bytes()
        .expect("a module record serialises")
        .to_vec()
}

/// Why weights bytes (a snapshot, a policy file's or a checkpoint's) were not loaded.
#[derive(Debug, thiserror::Error)]
pub enum WeightsError {
    /// Not a record burn reads, or one of another model's shape.
    #[error(transparent)]
    Record(#[from] burn::store::RecordError),
    /// A weight is NaN or infinite: every window sampled from it would be too.
    #[error("{count} weights are not finite (the first in parameter {first})")]
    NonFinite { count: usize, first: usize },
}

/// Loads weights bytes into a net built from `config`; a record of another shape, or one with a
/// non-finite weight, is refused.
pub fn net_from_bytes(
    config: &ModelConfig,
    bytes: &[u8],
    device: &Device,
) -> Result<TemporalUnet, WeightsError> {
    module_from_bytes(TemporalUnet::new(config, device), bytes)
}

/// Loads weights bytes into a Gaussian policy's network built from `config`, refused as
/// [`net_from_bytes`] refuses.
pub fn gaussian_from_bytes(
    config: &GaussianConfig,
    bytes: &[u8],
    device: &Device,
) -> Result<GaussianMlp, WeightsError> {
    module_from_bytes(GaussianMlp::new(config, device), bytes)
}

/// Loads weights bytes into `empty` (a module of the expected shape), refused as
/// [`net_from_bytes`] refuses.
pub fn module_from_bytes<M: Module>(empty: M, bytes: &[u8]) -> Result<M, WeightsError> {
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec()))?;
    let net = empty.try_load_record(record)?;
    let mut check = FiniteCheck::default();
    net.visit(&mut check);
    match check.first {
        Some(first) => Err(WeightsError::NonFinite {
            count: check.count,
            first,
        }),
        None => Ok(net),
    }
}

/// Counts non-finite weights, parameter by parameter.
#[derive(Default)]
struct FiniteCheck {
    params: usize,
    count: usize,
    first: Option<usize>,
}

impl ModuleVisitor for FiniteCheck {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let bad = param
            .val()
            .into_data()
            .iter::<f32>()
            .filter(|v| !v.is_finite())
            .count();
        if bad > 0 {
            self.count += bad;
            self.first.get_or_insert(self.params);
        }
        self.params += 1;
    }
}

/// Writes a policy plus any `extra` header entries (e.g. version, iteration) atomically.
pub fn save_policy(
    path: &Path,
    policy: &DiffusionPolicy,
    extra: Metadata,
) -> Result<(), CheckpointError> {
    let shape = serde_json::to_value(&policy.config).expect("config serialises");
    let header = PolicyHeader {
        kind: PolicyKind::Diffusion,
        shape,
        normalizer: &policy.normalizer,
        num_params: policy.num_params(),
    };
    header.write(path, extra, &weights_to_bytes(&policy.net))
}

/// Writes a Gaussian policy as [`save_policy`] writes a diffusion one: the same format, with
/// `policy_kind = "gaussian"` and its shape under `gaussian`.
pub fn save_gaussian_policy(
    path: &Path,
    policy: &GaussianPolicy,
    extra: Metadata,
) -> Result<(), CheckpointError> {
    let shape = serde_json::to_value(&policy.config).expect("config serialises");
    let header = PolicyHeader {
        kind: PolicyKind::Gaussian,
        shape,
        normalizer: &policy.normalizer,
        num_params: policy.net.num_params(),
    };
    header.write(path, extra, &module_to_bytes(&policy.net))
}

/// What every policy file's header holds beside the caller's entries: the format, the kind,
/// its shape (under `model` for a diffusion policy, `gaussian` for a Gaussian one), the
/// normaliser and the parameter count.
struct PolicyHeader<'a> {
    kind: PolicyKind,
    shape: serde_json::Value,
    normalizer: &'a Normalizer,
    num_params: usize,
}

impl PolicyHeader<'_> {
    fn write(self, path: &Path, extra: Metadata, weights: &[u8]) -> Result<(), CheckpointError> {
        let mut meta = extra;
        meta.insert("format".into(), POLICY_FORMAT.into());
        meta.insert("format_version".into(), POLICY_VERSION.into());
        meta.insert("policy_kind".into(), self.kind.name().into());
        let key = match self.kind {
            PolicyKind::Diffusion => "model",
            PolicyKind::Gaussian => "gaussian",
        };
        meta.insert(key.into(), self.shape);
        meta.insert(
            "normalizer".into(),
            serde_json::to_value(self.normalizer).expect("normaliser serialises"),
        );
        meta.insert("num_params".into(), self.num_params.into());
        write_tensor_file(
            path,
            meta,
            &[("weights", vec![weights.len()], TensorData::U8(weights))],
        )?;
        Ok(())
    }
}

/// The kind of policy a policy file holds (files without the key are diffusion policies),
/// after its format and version are checked.
fn kind_of(f: &TensorFile) -> Result<PolicyKind, CheckpointError> {
    let bad = |reason: String| CheckpointError::Invalid {
        path: f.path.clone(),
        reason,
    };
    if f.meta_str("format")? != POLICY_FORMAT {
        return Err(bad(format!(
            "not a dpail policy (format '{}')",
            f.meta_str("format")?
        )));
    }
    let version = f.meta_u64("format_version")?;
    if version != POLICY_VERSION {
        return Err(bad(format!(
            "policy format version {version}, this build reads {POLICY_VERSION}"
        )));
    }
    match f.metadata.get("policy_kind") {
        None => Ok(PolicyKind::Diffusion),
        Some(v) => v
            .as_str()
            .and_then(PolicyKind::parse)
            .ok_or_else(|| bad(format!("unknown policy_kind {v}"))),
    }
}

/// Reads a policy of either kind. With `expect`, a diffusion policy of another model shape is
/// refused; a Gaussian one must have the model's obs_dim and act_dim.
pub fn load_any_policy(
    path: &Path,
    expect: Option<&ModelConfig>,
    device: &Device,
) -> Result<(Policy, Metadata), CheckpointError> {
    let f = TensorFile::read(path)?;
    match kind_of(&f)? {
        PolicyKind::Diffusion => {
            let (p, meta) = diffusion_from_file(&f, expect, device)?;
            Ok((Policy::Diffusion(p), meta))
        }
        PolicyKind::Gaussian => {
            let (p, meta) = gaussian_from_file(&f, device)?;
            if let Some(want) = expect
                && (want.obs_dim, want.act_dim) != (p.config.obs_dim, p.config.act_dim)
            {
                return Err(CheckpointError::ShapeMismatch {
                    path: f.path.clone(),
                    found: serde_json::to_string(&p.config).unwrap_or_default(),
                    expected: format!("obs_dim {}, act_dim {}", want.obs_dim, want.act_dim),
                });
            }
            Ok((Policy::Gaussian(p), meta))
        }
    }
}

/// Reads a Gaussian policy file.
pub fn load_gaussian_policy(
    path: &Path,
    device: &Device,
) -> Result<(GaussianPolicy, Metadata), CheckpointError> {
    let f = TensorFile::read(path)?;
    match kind_of(&f)? {
        PolicyKind::Gaussian => gaussian_from_file(&f, device),
        other => Err(CheckpointError::Invalid {
            path: f.path.clone(),
            reason: format!("holds a {} policy, not a gaussian one", other.name()),
        }),
    }
}

fn gaussian_from_file(
    f: &TensorFile,
    device: &Device,
) -> Result<(GaussianPolicy, Metadata), CheckpointError> {
    let bad = |reason: String| CheckpointError::Invalid {
        path: f.path.clone(),
        reason,
    };
    let config: GaussianConfig = serde_json::from_value(f.meta("gaussian")?.clone())
        .map_err(|e| bad(format!("gaussian config: {e}")))?;
    config.validate().map_err(|e| bad(e.to_string()))?;
    let normalizer: Normalizer = serde_json::from_value(f.meta("normalizer")?.clone())
        .map_err(|e| bad(format!("normaliser: {e}")))?;
    normalizer
        .check(config.obs_dim + config.act_dim)
        .map_err(|e| bad(format!("{e} (the policy's transitions)")))?;
    let (_, bytes) = f.u8("weights")?;
    let net =
        gaussian_from_bytes(&config, &bytes, device).map_err(|e| bad(format!("weights: {e}")))?;
    Ok((
        GaussianPolicy {
            config,
            net,
            normalizer,
        },
        f.metadata.clone(),
    ))
}

/// Reads a diffusion policy. With `expect`, a file of another model shape is refused (clearly)
/// instead of being loaded.
pub fn load_policy(
    path: &Path,
    expect: Option<&ModelConfig>,
    device: &Device,
) -> Result<(DiffusionPolicy, Metadata), CheckpointError> {
    let f = TensorFile::read(path)?;
    diffusion_from_file(&f, expect, device)
}

fn diffusion_from_file(
    f: &TensorFile,
    expect: Option<&ModelConfig>,
    device: &Device,
) -> Result<(DiffusionPolicy, Metadata), CheckpointError> {
    let bad = |reason: String| CheckpointError::Invalid {
        path: f.path.clone(),
        reason,
    };
    let kind = kind_of(f)?;
    if kind != PolicyKind::Diffusion {
        return Err(bad(format!(
            "holds a {} policy, not a diffusion one",
            kind.name()
        )));
    }
    let config: ModelConfig = serde_json::from_value(f.meta("model")?.clone())
        .map_err(|e| bad(format!("model config: {e}")))?;
    config.validate().map_err(|e| bad(e.to_string()))?;
    if let Some(want) = expect
        && *want != config
    {
        return Err(CheckpointError::ShapeMismatch {
            path: f.path.clone(),
            found: serde_json::to_string(&config).unwrap_or_default(),
            expected: serde_json::to_string(want).unwrap_or_default(),
        });
    }
    let normalizer: Normalizer = serde_json::from_value(f.meta("normalizer")?.clone())
        .map_err(|e| bad(format!("normaliser: {e}")))?;
    normalizer
        .check(config.transition_dim())
        .map_err(|e| bad(format!("{e} (the model's transitions)")))?;
    let (_, bytes) = f.u8("weights")?;
    let net = net_from_bytes(&config, &bytes, device).map_err(|e| bad(format!("weights: {e}")))?;
    let mut policy = DiffusionPolicy::new(config, normalizer, device);
    policy.net = net;
    Ok((policy, f.metadata.clone()))
}
