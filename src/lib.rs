//! Test-only root package: the cross-crate scenarios live in `tests/`.
