//! Training checkpoints: named groups of tensors (a model's float tensors, an EMA copy, a
//! teacher, an optimiser's moments), the run's config and its position, in one
//! [`hyperdet_data::container`] file (magic `HDCK`, version 2) written atomically.
//!
//! Header (JSON): `config` (the run's config as JSON), `config_key` (its FNV-1a), `position`
//! (epoch, batch, step) and per group its `name`, optimiser `step` (optimiser groups only), an
//! architecture `fingerprint` (FNV-1a of its shape list) and `shapes` (one per slot, `null` for
//! an empty slot: a parameter without Adam moments yet). Payload: every present tensor's
//! little-endian `f32` data, groups in order. A file that is truncated, altered, crafted
//! (lengths that do not fit) or from another model is an error naming it, not a panic.
//!
//! Version 1 (`HDCKPT01`, one model and one optimiser) is not read: such a file is an error
//! saying so; rerun with `--restart`.

use anyhow::{Context, Result, bail};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::tensor::{Tensor, TensorData};
use hyperdet_data::container::{self, Kind, Reader, put_f32s};
use hyperdet_data::hash::fnv1a_hex;
use serde::{Deserialize, Serialize};
use std::path::Path;

use super::optim::{AdamState, Moments};

/// The container kind of checkpoints.
pub const KIND: Kind = Kind {
    magic: *b"HDCK",
    version: 2,
    name: "checkpoint",
};

/// Where the run stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Position {
    /// Epoch in progress (0-based).
    pub epoch: usize,
    /// Batches of that epoch already done.
    pub batch: usize,
    /// Optimiser steps done in all.
    pub step: usize,
}

/// One tensor, flattened.
#[derive(Debug, Clone, PartialEq)]
pub struct Flat {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A named list of tensor slots.
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    pub name: String,
    /// Steps taken, for an optimiser group.
    pub step: Option<usize>,
    pub slots: Vec<Option<Flat>>,
}

impl Group {
    fn shapes(&self) -> Vec<Option<Vec<usize>>> {
        self.slots
            .iter()
            .map(|s| s.as_ref().map(|f| f.shape.clone()))
            .collect()
    }
}

/// The architecture fingerprint of a list of slot shapes.
pub fn fingerprint(shapes: &[Option<Vec<usize>>]) -> String {
    fnv1a_hex(&serde_json::to_vec(shapes).expect("shapes serialise"))
}

/// The key of a config: FNV-1a of its JSON.
pub fn config_key(config: &serde_json::Value) -> String {
    fnv1a_hex(&serde_json::to_vec(config).expect("config serialises"))
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct GroupHeader {
    name: String,
    step: Option<usize>,
    fingerprint: String,
    shapes: Vec<Option<Vec<usize>>>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    config: serde_json::Value,
    config_key: String,
    position: Position,
    groups: Vec<GroupHeader>,
}

struct Collect {
    slots: Vec<Option<Flat>>,
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let shape = t.dims().to_vec();
        let data = t
            .into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        self.slots.push(Some(Flat { shape, data }));
    }
}

/// The module's float tensors in visiting order. Visited through `valid()`, which folds burn's
/// pending per-thread batch-norm running-stat updates into the values (a plain visit reads them
/// one step stale).
pub fn module_tensors<M: Module>(module: &M) -> Vec<Flat> {
    let mut c = Collect { slots: Vec::new() };
    module.valid().visit(&mut c);
    c.slots.into_iter().flatten().collect()
}

/// A checkpoint in memory: build it with [`Checkpoint::new`] and the `with_*` methods, then
/// [`Checkpoint::save`]; or [`Checkpoint::read`] one and take its groups back.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub config: serde_json::Value,
    pub position: Position,
    pub groups: Vec<Group>,
}

impl Checkpoint {
    pub fn new(config: &serde_json::Value, position: Position) -> Self {
        Self {
            config: config.clone(),
            position,
            groups: Vec::new(),
        }
    }

    /// Adds a module's float tensors as group `name`.
    pub fn with_module<M: Module>(mut self, name: &str, module: &M) -> Self {
        self.groups.push(Group {
            name: name.into(),
            step: None,
            slots: module_tensors(module).into_iter().map(Some).collect(),
        });
        self
    }

    /// Adds an optimiser's state as group `name` (two slots per tensor: `m`, `v`).
    pub fn with_adam(mut self, name: &str, state: &AdamState) -> Self {
        let mut slots = Vec::with_capacity(2 * state.moments.len());
        for m in &state.moments {
            match m {
                Some(mo) => {
                    slots.push(Some(Flat {
                        shape: vec![mo.m.len()],
                        data: mo.m.clone(),
                    }));
                    slots.push(Some(Flat {
                        shape: vec![mo.v.len()],
                        data: mo.v.clone(),
                    }));
                }
                None => slots.extend([None, None]),
            }
        }
        self.groups.push(Group {
            name: name.into(),
            step: Some(state.step),
            slots,
        });
        self
    }

    /// The group `name`.
    pub fn group(&self, name: &str) -> Result<&Group> {
        self.groups
            .iter()
            .find(|g| g.name == name)
            .with_context(|| {
                format!(
                    "checkpoint has no group {name:?} (it has {:?})",
                    self.groups.iter().map(|g| &g.name).collect::<Vec<_>>()
                )
            })
    }

    /// The float tensors of module group `name`.
    pub fn module_tensors(&self, name: &str) -> Result<Vec<&Flat>> {
        let g = self.group(name)?;
        g.slots
            .iter()
            .map(|s| s.as_ref())
            .collect::<Option<Vec<_>>>()
            .with_context(|| format!("checkpoint group {name:?} is not a module (empty slots)"))
    }

    /// `module` with the tensors of group `name` (an error if the architecture differs).
    pub fn load_module<M: Module>(&self, name: &str, module: M) -> Result<M> {
        let tensors = self.module_tensors(name)?;
        let mut l = Load {
            tensors: &tensors,
            index: 0,
            error: None,
        };
        let module = module.map(&mut l);
        if let Some(e) = l.error {
            bail!("checkpoint group {name:?} does not fit this model: {e}");
        }
        if l.index != tensors.len() {
            bail!(
                "checkpoint group {name:?} does not fit this model: it has {} tensors, the model {}",
                tensors.len(),
                l.index
            );
        }
        Ok(module)
    }

    /// The optimiser state of group `name`.
    pub fn adam(&self, name: &str) -> Result<AdamState> {
        let g = self.group(name)?;
        let step = g
            .step
            .with_context(|| format!("checkpoint group {name:?} is not an optimiser state"))?;
        if g.slots.len() % 2 != 0 {
            bail!("checkpoint group {name:?}: odd number of moment slots");
        }
        let moments = g
            .slots
            .chunks_exact(2)
            .map(|c| match (&c[0], &c[1]) {
                (Some(m), Some(v)) if m.data.len() == v.data.len() => Ok(Some(Moments {
                    m: m.data.clone(),
                    v: v.data.clone(),
                })),
                (None, None) => Ok(None),
                _ => bail!("checkpoint group {name:?}: unpaired Adam moments"),
            })
            .collect::<Result<_>>()?;
        Ok(AdamState { step, moments })
    }

    /// Serialises the checkpoint.
    pub fn encode(&self) -> Result<Vec<u8>> {
        let header = Header {
            config: self.config.clone(),
            config_key: config_key(&self.config),
            position: self.position,
            groups: self
                .groups
                .iter()
                .map(|g| {
                    let shapes = g.shapes();
                    GroupHeader {
                        name: g.name.clone(),
                        step: g.step,
                        fingerprint: fingerprint(&shapes),
                        shapes,
                    }
                })
                .collect(),
        };
        let mut payload = Vec::new();
        for f in self.groups.iter().flat_map(|g| g.slots.iter().flatten()) {
            if f.data.len() != f.shape.iter().product::<usize>() {
                bail!(
                    "tensor of shape {:?} holds {} values",
                    f.shape,
                    f.data.len()
                );
            }
            put_f32s(&mut payload, &f.data);
        }
        Ok(container::encode(KIND, &header, &payload)?)
    }

    /// Writes the checkpoint atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.encode()?;
        hyperdet_data::atomic::write_atomic(path, &bytes)
            .with_context(|| format!("writing checkpoint {}", path.display()))
    }

    /// Parses a checkpoint; `path` names it in errors.
    pub fn decode(bytes: &[u8], path: &Path) -> Result<Self> {
        if bytes.starts_with(b"HDCKPT01") {
            bail!(
                "{}: a version 1 checkpoint (an older build's); it is not read: rerun with --restart",
                path.display()
            );
        }
        let (header, payload): (Header, _) = container::decode(KIND, bytes, path)?;
        let what = || format!("checkpoint {}", path.display());
        if header.config_key != config_key(&header.config) {
            bail!("{}: config key does not match its config", what());
        }
        let mut r = Reader::new(payload, path);
        let mut groups = Vec::with_capacity(header.groups.len());
        for g in header.groups {
            if g.fingerprint != fingerprint(&g.shapes) {
                bail!(
                    "{}: group {:?}: fingerprint does not match its shapes",
                    what(),
                    g.name
                );
            }
            let mut slots = Vec::with_capacity(g.shapes.len());
            for (i, s) in g.shapes.into_iter().enumerate() {
                let Some(shape) = s else {
                    slots.push(None);
                    continue;
                };
                let n = shape
                    .iter()
                    .try_fold(1usize, |a, &d| a.checked_mul(d))
                    .with_context(|| {
                        format!("{}: group {:?} tensor {i}: shape overflows", what(), g.name)
                    })?;
                let data = r.f32s(n, &format!("group {:?} tensor {i}", g.name))?;
                slots.push(Some(Flat { shape, data }));
            }
            groups.push(Group {
                name: g.name,
                step: g.step,
                slots,
            });
        }
        r.finish()?;
        Ok(Self {
            config: header.config,
            position: header.position,
            groups,
        })
    }

    /// Reads and verifies a checkpoint.
    pub fn read(path: &Path) -> Result<Self> {
        Self::decode(&container::read_bytes(path)?, path)
    }

    /// An error unless the checkpoint was written under `config`.
    pub fn check_config(&self, config: &serde_json::Value, path: &Path) -> Result<()> {
        if self.config != *config {
            bail!(
                "{} was written with another config (key {}, this run's {}); remove it, pass --restart, or restore the config",
                path.display(),
                config_key(&self.config),
                config_key(config)
            );
        }
        Ok(())
    }
}

/// The checkpoint a run resumes from: `None` when `resume` is off or there is none yet; an
/// error when it is unreadable or was written under another config. The temporary files a
/// killed run left in the checkpoint's directory go first.
pub fn resume(path: &Path, config: &serde_json::Value, resume: bool) -> Result<Option<Checkpoint>> {
    if let Some(dir) = path.parent() {
        hyperdet_data::atomic::remove_stale_temps(dir)
            .with_context(|| format!("clearing temporary files in {}", dir.display()))?;
    }
    if !resume || !path.exists() {
        return Ok(None);
    }
    let ck = Checkpoint::read(path)?;
    ck.check_config(config, path)?;
    Ok(Some(ck))
}

struct Load<'a> {
    tensors: &'a [&'a Flat],
    index: usize,
    error: Option<String>,
}

impl ModuleMapper for Load<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let i = self.index;
        self.index += 1;
        let (id, tensor, mapper) = param.consume();
        let shape = tensor.dims().to_vec();
        match self.tensors.get(i) {
            Some(f) if f.shape == shape => {
                let require_grad = tensor.is_require_grad();
                let device = tensor.device();
                let mut t = Tensor::<D>::from_data(TensorData::new(f.data.clone(), shape), &device);
                if require_grad {
                    t = t.require_grad();
                }
                Param::from_mapped_value(id, t, mapper)
            }
            f => {
                if self.error.is_none() {
                    self.error = Some(format!(
                        "tensor {i}: checkpoint has shape {:?}, the model {shape:?}",
                        f.map(|f| &f.shape)
                    ));
                }
                Param::from_mapped_value(id, tensor, mapper)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hyperdet_data::hash::fnv1a;

    fn sample() -> Checkpoint {
        let mut ck = Checkpoint::new(
            &serde_json::json!({"lr": 1e-3}),
            Position {
                epoch: 1,
                batch: 2,
                step: 7,
            },
        );
        ck.groups.push(Group {
            name: "model".into(),
            step: None,
            slots: vec![
                Some(Flat {
                    shape: vec![2, 3],
                    data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
                }),
                Some(Flat {
                    shape: vec![1],
                    data: vec![-1.5],
                }),
            ],
        });
        ck.with_adam(
            "optim",
            &AdamState {
                step: 7,
                moments: vec![
                    Some(Moments {
                        m: vec![0.5; 6],
                        v: vec![0.25; 6],
                    }),
                    None,
                ],
            },
        )
    }

    #[test]
    fn round_trips_groups_and_optimiser_state() {
        let ck = sample();
        let bytes = ck.encode().unwrap();
        let back = Checkpoint::decode(&bytes, Path::new("c")).unwrap();
        assert_eq!(back, ck);
        let a = back.adam("optim").unwrap();
        assert_eq!(a.step, 7);
        assert_eq!(a.moments[0].as_ref().unwrap().v, vec![0.25; 6]);
        assert!(a.moments[1].is_none());
        assert!(back.group("ema").is_err());
        assert!(back.adam("model").is_err());
    }

    #[test]
    fn every_truncation_is_an_error() {
        let bytes = sample().encode().unwrap();
        for len in 0..bytes.len() {
            assert!(Checkpoint::decode(&bytes[..len], Path::new("t")).is_err());
        }
        let e = Checkpoint::decode(b"HDCKPT01\0\0\0\0\0\0\0\0", Path::new("/r/old.hdck"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("version 1") && e.contains("/r/old.hdck"), "{e}");
    }

    /// Re-seals bytes with a correct checksum, as a crafted (not merely corrupt) file has.
    fn reseal(mut body: Vec<u8>) -> Vec<u8> {
        let s = fnv1a(&body);
        body.extend_from_slice(&s.to_le_bytes());
        body
    }

    #[test]
    fn crafted_lengths_are_errors_not_panics() {
        // A header length of u32::MAX (the old format's unchecked `16 + hlen`).
        let mut b = b"HDCK".to_vec();
        b.extend_from_slice(&2u32.to_le_bytes());
        b.extend_from_slice(&u32::MAX.to_le_bytes());
        b.extend_from_slice(b"{}");
        let e = Checkpoint::decode(&reseal(b), Path::new("/c/huge.hdck"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/c/huge.hdck") && e.contains("past the end"),
            "{e}"
        );
        // A header whose shapes claim more data than the payload, or overflow usize.
        for shape in [
            vec![1usize << 40],
            vec![usize::MAX, 2],
            vec![1 << 32, 1 << 32],
        ] {
            let shapes = vec![Some(shape)];
            let config = serde_json::json!({});
            let h = serde_json::json!({
                "config": config,
                "config_key": config_key(&config),
                "position": Position::default(),
                "groups": [{"name": "model", "step": null,
                            "fingerprint": fingerprint(&shapes), "shapes": shapes}],
            });
            let bytes = container::encode(KIND, &h, &[0u8; 16]).unwrap();
            let e = Checkpoint::decode(&bytes, Path::new("/c/shape.hdck"))
                .unwrap_err()
                .to_string();
            assert!(e.contains("/c/shape.hdck"), "{e}");
        }
    }

    #[test]
    fn another_config_is_an_error_naming_both_keys() {
        let ck = sample();
        let other = serde_json::json!({"lr": 2e-3});
        let e = ck
            .check_config(&other, Path::new("run/ck.hdck"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("another config"), "{e}");
        assert!(e.contains(&config_key(&ck.config)) && e.contains(&config_key(&other)));
        ck.check_config(&ck.config.clone(), Path::new("x")).unwrap();
    }
}
