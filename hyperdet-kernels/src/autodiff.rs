//! The glue that records a host kernel as ONE operation of burn's autodiff graph on the CPU
//! backend (Flex): the dense convolution here, the sparse convolution and the sparse batch
//! norm of hyperdet-det.
//!
//! burn 0.22 exposes this through its backend-extension API: `Tensor::try_into_primitive` gives
//! the `Autodiff<Flex, C>` primitive of a tracked tensor (`C` the device's checkpointing
//! strategy, so both strategies are tried), `Backward::prepare` / `OpsKind::{Tracked,
//! UnTracked}` record the step, and `Gradients::{consume, register}` move the gradients in the
//! backward (written by each operation's `Backward` impl, with [`flex`] and [`host_f32`]).

use burn::backend::autodiff::checkpoint::strategy::{
    BalancedCheckpointing, CheckpointStrategy, NoCheckpointing,
};
use burn::backend::autodiff::ops::{Backward, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{
    Autodiff, BackendTensor, BackendTypes, DispatchKindConversion, DispatchTensor, Flex,
};
use burn::tensor::{Shape, Tensor, TensorData};

/// A contiguous `f32` view of a Flex tensor (a copy only where it is a strided view).
///
/// # Panics
/// If the tensor does not hold `f32`.
pub fn host_f32(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(
            t.to_contiguous()
                .into_data()
                .try_into_vec::<f32>()
                .expect("an f32 tensor"),
        ),
    }
}

/// A Flex tensor of `values` in `shape` (row-major).
pub fn flex(values: Vec<f32>, shape: impl Into<Shape>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// A float tensor of any rank, as an operand of [`record`].
pub trait Operand {
    /// The tensor as burn's dispatch layer holds it (a handle, not a copy).
    fn dispatch(&self) -> DispatchTensor;
}

impl<const D: usize> Operand for Tensor<D> {
    fn dispatch(&self) -> DispatchTensor {
        self.clone().into_dispatch()
    }
}

/// Records `op` over `operands` as one autodiff step where every operand lives on the CPU
/// autodiff backend (tracked or not), else `None` (the caller then takes another path).
/// `forward` gets the operands' Flex primitives (shared buffers, not copies) and returns the
/// output, the state the backward reads (dropped where no operand is tracked) and anything
/// else the caller wants back.
pub fn record<Op, const N: usize, const D: usize, X>(
    op: Op,
    operands: [&dyn Operand; N],
    forward: impl FnOnce([FlexTensor; N]) -> (FlexTensor, Op::State, X),
) -> Option<(Tensor<D>, X)>
where
    Op: Backward<Flex, N>,
{
    // The device's checkpointing strategy fixes the autodiff backend's type parameter.
    if let Some(tracked) = on::<NoCheckpointing, N>(&operands) {
        return Some(finish::<NoCheckpointing, Op, N, D, X>(op, tracked, forward));
    }
    let tracked = on::<BalancedCheckpointing, N>(&operands)?;
    Some(finish::<BalancedCheckpointing, Op, N, D, X>(
        op, tracked, forward,
    ))
}

/// The autodiff primitive of the CPU backend under strategy `C`.
type Tracked<C> = <Autodiff<Flex, C> as BackendTypes>::FloatTensorPrimitive;

/// The operands as `Autodiff<Flex, C>` primitives, `None` where one lives elsewhere.
fn on<C, const N: usize>(operands: &[&dyn Operand; N]) -> Option<[Tracked<C>; N]>
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
{
    let mut out = Vec::with_capacity(N);
    for t in operands {
        match <DispatchTensor as DispatchKindConversion<Autodiff<Flex, C>>>::try_into_backend(
            t.dispatch(),
        ) {
            Ok(BackendTensor::Float(p)) => out.push(p),
            _ => return None,
        }
    }
    out.try_into().ok()
}

fn finish<C, Op, const N: usize, const D: usize, X>(
    op: Op,
    tracked: [Tracked<C>; N],
    forward: impl FnOnce([FlexTensor; N]) -> (FlexTensor, Op::State, X),
) -> (Tensor<D>, X)
where
    C: CheckpointStrategy,
    DispatchTensor: DispatchKindConversion<Autodiff<Flex, C>>,
    Op: Backward<Flex, N>,
{
    let (out, state, extra) = forward(tracked.each_ref().map(|t| t.primitive().clone()));
    let out = match op
        .prepare::<C>(tracked.each_ref().map(|t| t.node()))
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => prep.finish(state, out),
        OpsKind::UnTracked(prep) => prep.finish(out),
    };
    (Tensor::from_primitive::<Autodiff<Flex, C>>(out), extra)
}
