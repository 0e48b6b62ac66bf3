//! Loss input errors.

use thiserror::Error;

/// Inputs a loss cannot combine.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum LossError {
    /// Two inputs that must agree in shape do not.
    #[error("{what}: shape {got:?}, expected {expected:?}")]
    Shape {
        what: &'static str,
        got: Vec<usize>,
        expected: Vec<usize>,
    },
}
