//! Sparse convolution layers: submanifold and regular (strided), any number of spatial axes,
//! any kernel size, stride, padding and dilation, computed with burn ops so that gradients
//! reach the input features, the weight and the bias.
//!
//! Three ways to run the same rules (ALGORITHMS.md section 7), all gather -> matmul ->
//! scatter-add; the rule book itself is built once per indice key outside the graph:
//! - [`Formulation::NeighbourTable`], (b): one gather of `[N_out, K * C_in]` through the
//!   neighbour table (inactive cells read an appended zero row) and one matmul with the weight
//!   as `[K * C_in, C_out]`; the gather's backward is the scatter-add.
//! - [`Formulation::RuleBook`], (a) as spconv runs it: per kernel offset, gather its input rows,
//!   multiply by `W_k`, scatter-add into its output rows. On the CPU backend this runs on host
//!   buffers ([`super::host`]), for training as one autodiff operation whose backward runs the
//!   same rules ([`super::grad`]); elsewhere as [`Formulation::RuleBookOps`].
//! - [`Formulation::RuleBookOps`], (a) in burn tensor ops on any backend: about 3 K ops
//!   (select, matmul, select-assign per offset), each recorded for autodiff.
//! - [`Formulation::RuleBookBatched`], (a) in three ops: the pairs of every offset padded to
//!   the largest offset and multiplied in one batched matmul `[K, width, C_in] x [K, C_in, C_out]`.
//!
//! A submanifold layer's centre offset maps every site to itself; the rule-book forms compute
//! it as one plain `x W_centre` product and leave it out of the pairs.

use burn::backend::Flex;
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::Initializer;
use burn::tensor::{DType, IndexingUpdateOp, Tensor};

use super::error::SparseError;
use super::geometry::{ConvGeometry, ConvKind};
use super::rules::RuleBook;
use super::tensor::SparseTensor;

/// How a layer turns its rule book into tensor ops (see the module doc).
#[derive(Config, Debug, Copy, PartialEq, Eq, Hash)]
pub enum Formulation {
    /// (b): one gather through the neighbour table and one matmul.
    NeighbourTable,
    /// (a): gather, matmul and scatter-add per kernel offset, on host buffers where the
    /// backend is the CPU one (forward and backward), as [`Formulation::RuleBookOps`] elsewhere.
    RuleBook,
    /// (a) as burn tensor ops (any backend; the autodiff graph records each op).
    RuleBookOps,
    /// (a) batched: the offsets' pairs padded to one width, one batched matmul.
    RuleBookBatched,
}

impl Default for Formulation {
    /// (a) per offset: the fastest forward at every radar layer size measured, and the fastest
    /// forward + backward but at the sparsest (stride-1, 16-channel) layer, where
    /// [`Formulation::RuleBookBatched`] wins (`cargo bench -p hyperdet-det --bench sparse`).
    fn default() -> Self {
        Formulation::RuleBook
    }
}

/// A sparse convolution layer's configuration.
///
/// Per-axis values (`kernel_size`, `stride`, `padding`, `dilation`) take one value for every
/// axis or one per spatial axis in the tensor's order (`[z, y, x]` or `[y, x]`).
#[derive(Config, Debug)]
pub struct SparseConvConfig {
    /// Input feature channels.
    pub in_channels: usize,
    /// Output feature channels.
    pub out_channels: usize,
    /// Submanifold (keeps the sites) or regular (makes the sites the kernel reaches).
    pub kind: ConvKind,
    /// Kernel extent per axis.
    #[config(default = "vec![3]")]
    pub kernel_size: Vec<usize>,
    /// Stride per axis (1 for a submanifold layer).
    #[config(default = "vec![1]")]
    pub stride: Vec<usize>,
    /// Zero padding per axis of a regular layer (a submanifold layer's is implied).
    #[config(default = "vec![0]")]
    pub padding: Vec<usize>,
    /// Dilation per axis.
    #[config(default = "vec![1]")]
    pub dilation: Vec<usize>,
    /// A bias per output channel (OpenPCDet's backbones have none: a batch norm follows).
    #[config(default = false)]
    pub bias: bool,
    /// Layers naming the same key over the same sites share one rule book (spconv's
    /// `indice_key`); `None` builds the rules for this call alone.
    pub indice_key: Option<String>,
    /// How the rules become tensor ops.
    #[config(default = "Formulation::default()")]
    pub formulation: Formulation,
    /// Weight and bias initialiser (fan in `K * in_channels`); the default is PyTorch's and
    /// spconv's (`kaiming_uniform_(a = sqrt(5))`, i.e. `U(-1/sqrt(fan_in), 1/sqrt(fan_in))`).
    #[config(
        default = "Initializer::KaimingUniform { gain: 1.0 / 3.0f64.sqrt(), fan_out_only: false }"
    )]
    pub initializer: Initializer,
}

impl SparseConvConfig {
    /// A submanifold layer with a cubic kernel of `kernel` cells.
    pub fn submanifold(in_channels: usize, out_channels: usize, kernel: usize) -> Self {
        Self::new(in_channels, out_channels, ConvKind::Submanifold).with_kernel_size(vec![kernel])
    }

    /// A regular layer with a cubic kernel, one stride and one padding for all axes.
    pub fn regular(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
    ) -> Self {
        Self::new(in_channels, out_channels, ConvKind::Regular)
            .with_kernel_size(vec![kernel])
            .with_stride(vec![stride])
            .with_padding(vec![padding])
    }

    fn spec<const S: usize>(&self) -> Result<(ConvSpec, usize), SparseError> {
        let g = ConvGeometry::<S>::resolve(
            self.kind,
            &self.kernel_size,
            &self.stride,
            &self.padding,
            &self.dilation,
        )?;
        for (what, v) in [
            ("in_channels", self.in_channels),
            ("out_channels", self.out_channels),
        ] {
            if v == 0 {
                return Err(SparseError::NotPositive {
                    what,
                    values: vec![v],
                });
            }
        }
        let spec = ConvSpec {
            kind: self.kind,
            kernel_size: g.kernel.to_vec(),
            stride: g.stride.to_vec(),
            padding: g.padding.to_vec(),
            dilation: g.dilation.to_vec(),
            indice_key: self.indice_key.clone(),
            formulation: self.formulation,
        };
        Ok((spec, g.kernel_volume()))
    }

    /// Builds the layer for tensors of `S` spatial axes.
    pub fn init<const S: usize>(
        &self,
        device: &burn::tensor::Device,
    ) -> Result<SparseConv, SparseError> {
        let (spec, k) = self.spec::<S>()?;
        let fan_in = k * self.in_channels;
        let weight = self.initializer.init_with(
            [k, self.in_channels, self.out_channels],
            Some(fan_in),
            Some(k * self.out_channels),
            device,
        );
        let bias = self.bias.then(|| {
            self.initializer.init_with(
                [self.out_channels],
                Some(fan_in),
                Some(k * self.out_channels),
                device,
            )
        });
        Ok(SparseConv { weight, bias, spec })
    }

    /// Builds the layer with the given weight `[K, in_channels, out_channels]` (offsets
    /// row-major over the kernel window) and bias `[out_channels]` (required when `bias` is set,
    /// refused when not).
    pub fn init_with<const S: usize>(
        &self,
        weight: Tensor<3>,
        bias: Option<Tensor<1>>,
    ) -> Result<SparseConv, SparseError> {
        let (spec, k) = self.spec::<S>()?;
        let expected = vec![k, self.in_channels, self.out_channels];
        if weight.dims().to_vec() != expected {
            return Err(SparseError::Shape {
                what: "sparse conv weight",
                got: weight.dims().to_vec(),
                expected,
            });
        }
        let bias = match (self.bias, bias) {
            (true, Some(b)) if b.dims() == [self.out_channels] => Some(Param::from_tensor(b)),
            (false, None) => None,
            (_, b) => {
                return Err(SparseError::Shape {
                    what: "sparse conv bias",
                    got: b.map(|b| b.dims().to_vec()).unwrap_or_default(),
                    expected: if self.bias {
                        vec![self.out_channels]
                    } else {
                        vec![]
                    },
                });
            }
        };
        Ok(SparseConv {
            weight: Param::from_tensor(weight),
            bias,
            spec,
        })
    }
}

/// The geometry and rule sharing of a built layer (not learnt, not recorded).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConvSpec {
    pub kind: ConvKind,
    pub kernel_size: Vec<usize>,
    pub stride: Vec<usize>,
    pub padding: Vec<usize>,
    pub dilation: Vec<usize>,
    pub indice_key: Option<String>,
    pub formulation: Formulation,
}

/// A sparse convolution layer (build it with [`SparseConvConfig`]).
#[derive(Module, Debug)]
pub struct SparseConv {
    /// `[K, C_in, C_out]`, kernel offsets row-major over the window (first axis slowest).
    pub weight: Param<Tensor<3>>,
    /// `[C_out]`.
    pub bias: Option<Param<Tensor<1>>>,
    /// Geometry, indice key and formulation.
    #[module(skip)]
    pub spec: ConvSpec,
}

impl SparseConv {
    /// The geometry for `S` spatial axes.
    pub fn geometry<const S: usize>(&self) -> Result<ConvGeometry<S>, SparseError> {
        ConvGeometry::resolve(
            self.spec.kind,
            &self.spec.kernel_size,
            &self.spec.stride,
            &self.spec.padding,
            &self.spec.dilation,
        )
    }

    /// Applies the layer with its configured formulation.
    pub fn forward<const S: usize>(
        &self,
        input: &SparseTensor<S>,
    ) -> Result<SparseTensor<S>, SparseError> {
        self.forward_with(input, self.spec.formulation)
    }

    /// Applies the layer with the given formulation (the results agree to rounding).
    pub fn forward_with<const S: usize>(
        &self,
        input: &SparseTensor<S>,
        formulation: Formulation,
    ) -> Result<SparseTensor<S>, SparseError> {
        let geometry = self.geometry::<S>()?;
        let [k, cin, cout] = self.weight.dims();
        if k != geometry.kernel_volume() {
            return Err(SparseError::Shape {
                what: "sparse conv weight (built for another number of axes?)",
                got: vec![k, cin, cout],
                expected: vec![geometry.kernel_volume(), cin, cout],
            });
        }
        if input.channels() != cin {
            return Err(SparseError::Channels {
                layer: "sparse conv",
                expected: cin,
                got: input.channels(),
            });
        }
        let rules =
            input
                .cache()
                .rules(self.spec.indice_key.as_deref(), input.sites(), geometry)?;
        let x = input.features().clone();
        let weight = self.weight.val();
        let out = if rules.out_len() == 0 {
            Tensor::zeros([0, cout], &x.device())
        } else {
            match formulation {
                Formulation::NeighbourTable => neighbour_table(x, weight, &rules),
                // Off the CPU backend the host path would copy both operands to the host and
                // the result back: the tensor formulation, on the device.
                Formulation::RuleBook if !on_host(&x) => per_offset(x, weight, &rules),
                // Without autodiff no gradient can be asked for: the host forward.
                Formulation::RuleBook if !x.is_autodiff() => per_offset_host(x, weight, &rules),
                // With autodiff: one recorded operation, forward and backward on the host.
                Formulation::RuleBook => super::grad::per_offset(&x, &weight, &rules)
                    .unwrap_or_else(|| per_offset(x, weight, &rules)),
                Formulation::RuleBookOps => per_offset(x, weight, &rules),
                Formulation::RuleBookBatched => batched(x, weight, &rules),
            }
        };
        let out = match &self.bias {
            Some(b) if rules.out_len() > 0 => out + b.val().unsqueeze_dim::<2>(0),
            _ => out,
        };
        input.derive(out, std::sync::Arc::clone(rules.out_sites()))
    }
}

/// Whether `x` lives on the CPU backend (Flex), where [`Formulation::RuleBook`] runs its rules
/// on host buffers; on any other device it runs as [`Formulation::RuleBookOps`].
pub fn on_host(x: &Tensor<2>) -> bool {
    x.device() == burn::tensor::Device::flex()
}

/// `x` with a zero row appended at index `N` (the row inactive cells read).
fn with_zero_row(x: Tensor<2>) -> Tensor<2> {
    let [_, c] = x.dims();
    let zero = Tensor::zeros([1, c], &x.device());
    Tensor::cat(vec![x, zero], 0)
}

/// The centre product `x W_centre` of a submanifold layer (`None` for a regular layer).
fn identity_product<const S: usize>(
    x: &Tensor<2>,
    weight: &Tensor<3>,
    rules: &RuleBook<S>,
) -> Option<Tensor<2>> {
    let [_, cin, cout] = weight.dims();
    rules.geometry().identity_offset().map(|c| {
        x.clone()
            .matmul(weight.clone().narrow(0, c, 1).reshape([cin, cout]))
    })
}

fn neighbour_table<const S: usize>(
    x: Tensor<2>,
    weight: Tensor<3>,
    rules: &RuleBook<S>,
) -> Tensor<2> {
    let [k, cin, cout] = weight.dims();
    let device = x.device();
    let gathered = with_zero_row(x).select(0, rules.table(&device).clone());
    gathered
        .reshape([rules.out_len(), k * cin])
        .matmul(weight.reshape([k * cin, cout]))
}

fn per_offset<const S: usize>(x: Tensor<2>, weight: Tensor<3>, rules: &RuleBook<S>) -> Tensor<2> {
    let [_, cin, cout] = weight.dims();
    let device = x.device();
    let mut out = identity_product(&x, &weight, rules)
        .unwrap_or_else(|| Tensor::zeros([rules.out_len(), cout], &device));
    for rule in &rules.offset_pairs(&device).offsets {
        let w = weight
            .clone()
            .narrow(0, rule.offset, 1)
            .reshape([cin, cout]);
        let product = x.clone().select(0, rule.input.clone()).matmul(w);
        out = out.select_assign(0, rule.output.clone(), product, IndexingUpdateOp::Add);
    }
    out
}

/// [`per_offset`] on host buffers ([`super::host`]), for tensors without autodiff; the tensor
/// path where the data cannot be read as `f32`.
fn per_offset_host<const S: usize>(
    x: Tensor<2>,
    weight: Tensor<3>,
    rules: &RuleBook<S>,
) -> Tensor<2> {
    let [n_in, cin] = x.dims();
    let [_, _, cout] = weight.dims();
    let device = x.device();
    // The operands read where they lie (no copies).
    let f32s = x.dtype() == DType::F32 && weight.dtype() == DType::F32;
    let (true, Ok(xp), Ok(wp)) = (
        f32s,
        x.clone().try_into_primitive::<Flex>(),
        weight.clone().try_into_primitive::<Flex>(),
    ) else {
        return per_offset(x, weight, rules);
    };
    let out = super::host::per_offset(
        &hyperdet_kernels::autodiff::host_f32(&xp),
        &hyperdet_kernels::autodiff::host_f32(&wp),
        [n_in, cin, cout],
        rules.out_len(),
        rules.geometry().identity_offset(),
        rules.host_offset_pairs(),
    );
    Tensor::from_data(
        burn::tensor::TensorData::new(out, [rules.out_len(), cout]),
        &device,
    )
}

fn batched<const S: usize>(x: Tensor<2>, weight: Tensor<3>, rules: &RuleBook<S>) -> Tensor<2> {
    let [_, cin, cout] = weight.dims();
    let device = x.device();
    let centre = identity_product(&x, &weight, rules);
    let Some(p) = rules.padded_pairs(&device) else {
        return centre.unwrap_or_else(|| Tensor::zeros([rules.out_len(), cout], &device));
    };
    let gathered =
        with_zero_row(x)
            .select(0, p.input.clone())
            .reshape([p.num_offsets, p.width, cin]);
    let w = weight.select(0, p.offsets.clone());
    let products = gathered.matmul(w).reshape([p.num_offsets * p.width, cout]);
    // Padding writes row `out_len`, dropped after the scatter.
    let scattered = Tensor::zeros([rules.out_len() + 1, cout], &device)
        .select_assign(0, p.output.clone(), products, IndexingUpdateOp::Add)
        .narrow(0, 0, rules.out_len());
    match centre {
        Some(c) => scattered + c,
        None => scattered,
    }
}
