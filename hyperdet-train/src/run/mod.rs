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
