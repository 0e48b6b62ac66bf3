//! Formulation (a) for training: a sparse convolution as ONE operation of burn's autodiff
//! graph on the CPU backend (Flex), whose forward and backward both run the layer's rule book
//! on host buffers ([`super::host`]: gather, `gemm`, scatter-add per kernel offset), instead of
//! about three tensor ops per offset (select, matmul, select-assign), each with its own
//! allocation, zeroing, index conversion and graph node, and as many again in the backward.
//!
//! The rule book is the one the layer's indice key already shares (built once per forward pass,
//! its host pairs made once): the backward node holds an `Arc` to it, so the forward and the
//! backward read the same pairs. Backward of `out = x W_c + sum_k scatter_k(gather_k(x) W_k)`
//! (ALGORITHMS.md section 7): `dX = dOut W_c^T + sum_k scatter_k'(gather_k'(dOut) W_k^T)`,
//! `dW_c = X^T dOut`, `dW_k = gather_k(X)^T gather_k'(dOut)`.
//!
//! Recorded through the host kernels' autodiff glue ([`hyperdet_kernels::autodiff::record`]);
//! tensors on another backend (or not `f32`) take the tensor path ([`super::conv`]).

use std::sync::Arc;

use burn::backend::Flex;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops};
use burn::backend::flex::FlexTensor;
use burn::tensor::{DType, Tensor};
use hyperdet_kernels::autodiff::{flex, host_f32, record};

use super::rules::RuleBook;

/// The layer's output `x W` through the rules (no bias), recorded as one autodiff step; `None`
/// where `x` and `weight` are not tracked-capable `f32` tensors of the CPU backend.
pub(crate) fn per_offset<const S: usize>(
    x: &Tensor<2>,
    weight: &Tensor<3>,
    rules: &Arc<RuleBook<S>>,
) -> Option<Tensor<2>> {
    if x.dtype() != DType::F32 || weight.dtype() != DType::F32 {
        return None;
    }
    let (out, ()) = record(SparseConvBackward::<S>, [x, weight], |[xp, wp]| {
        let (d, _) = dims(&xp, &wp);
        let out = {
            let xs = host_f32(&xp);
            let ws = host_f32(&wp);
            super::host::per_offset(
                &xs,
                &ws,
                d,
                rules.out_len(),
                rules.geometry().identity_offset(),
                rules.host_offset_pairs(),
            )
        };
        let state = ConvState {
            x: xp,
            weight: wp,
            rules: Arc::clone(rules),
        };
        (flex(out, [rules.out_len(), d[2]]), state, ())
    })?;
    Some(out)
}

/// The backward step's state: the forward operands (shared buffers, not copies) and the rules.
#[derive(Clone)]
struct ConvState<const S: usize> {
    x: FlexTensor,
    weight: FlexTensor,
    rules: Arc<RuleBook<S>>,
}

impl<const S: usize> std::fmt::Debug for ConvState<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ConvState")
            .field("x", &self.x)
            .field("weight", &self.weight)
            .field("out_len", &self.rules.out_len())
            .finish()
    }
}

#[derive(Debug)]
struct SparseConvBackward<const S: usize>;

/// `[n_in, cin, cout]` and the kernel volume of a layer from its operands.
fn dims(x: &FlexTensor, weight: &FlexTensor) -> ([usize; 3], usize) {
    let xs = x.layout().shape();
    let ws = weight.layout().shape();
    ([xs[0], xs[1], ws[2]], ws[0])
}

impl<const S: usize> Backward<Flex, 2> for SparseConvBackward<S> {
    type State = ConvState<S>;

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        _checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_w] = ops.parents;
        let dout = grads.consume::<Flex>(&ops.node);
        let ConvState { x, weight, rules } = ops.state;
        let (d, k) = dims(&x, &weight);
        let (dx, dw) = {
            let dout = host_f32(&dout);
            let xs = host_f32(&x);
            let ws = host_f32(&weight);
            super::host::per_offset_grads(
                &xs,
                &ws,
                &dout,
                d,
                rules.out_len(),
                rules.geometry().identity_offset(),
                rules.host_offset_pairs(),
                [node_x.is_some(), node_w.is_some()],
            )
        };
        if let (Some(node), Some(dx)) = (node_x, dx) {
            grads.register::<Flex>(node.id, flex(dx, [d[0], d[1]]));
        }
        if let (Some(node), Some(dw)) = (node_w, dw) {
            grads.register::<Flex>(node.id, flex(dw, [k, d[1], d[2]]));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sparse::geometry::{ConvGeometry, ConvKind};
    use crate::sparse::sites::Sites;
    use burn::tensor::{Device, TensorData};

    /// On the CPU autodiff device the layer is recorded as the host operation (not the tensor
    /// fallback), and its gradients reach both operands: for a 1 x 1 kernel with `W = 2 I`,
    /// `d sum(x W) / dx = 2` everywhere and `d / dW = column sums of x`.
    #[test]
    fn the_cpu_autodiff_device_takes_the_host_operation() {
        let dev = Device::flex().autodiff();
        let sites = Arc::new(Sites::<2>::from_byx(&[[0, 0, 0], [0, 1, 1]], [2, 2], 1).unwrap());
        let g = ConvGeometry::<2>::resolve(ConvKind::Submanifold, &[1], &[1], &[0], &[1]).unwrap();
        let rules = Arc::new(RuleBook::build(&sites, g).unwrap());
        let x = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [2, 2]), &dev)
            .require_grad();
        let w = Tensor::<3>::from_data(
            TensorData::new(vec![2.0f32, 0.0, 0.0, 2.0], [1, 2, 2]),
            &dev,
        )
        .require_grad();
        let out = per_offset(&x, &w, &rules).expect("the host operation on Flex autodiff");
        assert_eq!(
            out.clone().into_data().try_to_vec::<f32>().unwrap(),
            vec![2.0, 4.0, 6.0, 8.0]
        );
        let grads = out.sum().backward();
        let gx = x
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let gw = w
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert_eq!(gx, vec![2.0; 4]);
        assert_eq!(gw, vec![4.0, 4.0, 6.0, 6.0]);
        // Without autodiff there is no primitive of that backend: the caller's host forward.
        let plain =
            Tensor::<2>::from_data(TensorData::new(vec![1.0f32; 4], [2, 2]), &Device::flex());
        let wp =
            Tensor::<3>::from_data(TensorData::new(vec![1.0f32; 4], [1, 2, 2]), &Device::flex());
        assert!(per_offset(&plain, &wp, &rules).is_none());
    }
}
