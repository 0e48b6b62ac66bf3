//! Training infrastructure shared by every training loop (the detector's today; the
//! generator's EDM / flow-matching and the distillation loops next): what a loop needs besides
//! its model and its loss.
//!
//! - [`seed`]: seeded, race-free model initialisation and the per-epoch / per-batch RNGs that
//!   make a resumed run continue exactly;
//! - [`optim`]: Adam with decoupled weight decay, the one-cycle schedule and a global
//!   gradient-norm clip (OpenPCDet's `adam_onecycle`), generic over any burn `Module`;
//! - [`ema`]: an exponential moving average of a module's float tensors (EMA targets);
//! - [`checkpoint`]: named tensor groups (models, EMA copies, optimiser moments), the config
//!   and the run position in one container file, written atomically, resumed with checks;
//! - [`scalars`]: training scalars to tensorboard and to a JSON-lines file;
//! - [`progress`]: the one progress bar of the CLI;
//! - [`train_loop`]: the loop skeleton (resume, cursor, shuffle, `stop_after`, scalars,
//!   progress, checkpoints) every training loop plugs its step into;
//! - [`machine`]: the CPU a figure was measured on.
//!
//! User documentation: `docs/training.md`.

pub mod checkpoint;
pub mod cputime;
pub mod ema;
pub mod machine;
pub mod optim;
pub mod progress;
pub mod scalars;
pub mod seed;
pub mod train_loop;

/// The environment variable of a test hook: `HYPERDET_TEST_NONFINITE_LOSS=N` makes the loss of
/// optimiser step `N` (0-based) NaN in the detector, generator and distillation loops, so that
/// tests can check what a diverged run does (it stops with a one-line error before that step
/// changes any weight or writes any checkpoint).
pub const NONFINITE_LOSS_ENV: &str = "HYPERDET_TEST_NONFINITE_LOSS";

/// `loss`, or NaN at the step named by [`NONFINITE_LOSS_ENV`].
pub fn test_loss(loss: f64, step: usize) -> f64 {
    match std::env::var(NONFINITE_LOSS_ENV) {
        Ok(v) if v.trim().parse() == Ok(step) => f64::NAN,
        _ => loss,
    }
}
