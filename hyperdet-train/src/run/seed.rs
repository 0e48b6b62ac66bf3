//! Seeding: a model initialisation that is a function of the seed alone, and the per-epoch and
//! per-batch RNGs a training loop draws from, so that a run interrupted after any checkpoint and
//! resumed continues exactly where it stopped.
//!
//! burn's RNG is process-wide and a module's parameters are initialised lazily (at first use);
//! burn 0.22 also shares the state of unmaterialised parameters between clones (DESIGN.md). So
//! [`seeded_init`] seeds, builds and touches every parameter under one process-wide lock: no
//! other initialisation in the process can interleave its draws, and a clone taken afterwards
//! (a teacher or an EMA copy) is a real copy.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::sync::Mutex;

static INIT_LOCK: Mutex<()> = Mutex::new(());

struct Touch;

impl ModuleVisitor for Touch {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

/// Materialises every float parameter of `module` (burn initialises them at first use).
pub fn touch<M: Module>(module: &M) {
    module.visit(&mut Touch);
}

/// `build()` with burn's RNG on `device` seeded from `seed`, every parameter materialised
/// before the lock is released.
pub fn seeded_init<M: Module, E>(
    device: &Device,
    seed: u64,
    build: impl FnOnce() -> Result<M, E>,
) -> Result<M, E> {
    let _g = INIT_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    let module = build()?;
    touch(&module);
    Ok(module)
}

/// The RNG of an epoch's sample order: `ChaCha8(seed ^ epoch * golden ratio)`.
pub fn epoch_rng(seed: u64, epoch: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ (epoch as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

/// The RNG of one batch (augmentation, noise): `ChaCha8(seed)` on stream `epoch << 32 | batch`.
pub fn batch_rng(seed: u64, epoch: usize, batch: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(((epoch as u64) << 32) | batch as u64);
    rng
}
