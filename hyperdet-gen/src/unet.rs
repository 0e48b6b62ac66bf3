//! The conditional denoiser network shared by EDM, flow matching and consistency distillation
//! (paper Sec. 3.4, "Multi-View Generative Training"; ALGORITHMS.md 5 "Network").
//!
//! An ADM-style UNet (Dhariwal & Nichol 2021, `guided_diffusion/unet.py`, as EDM's
//! `DhariwalUNet` uses it): a sinusoidal embedding of the noise label -> Linear -> SiLU -> Linear;
//! ResBlocks (GroupNorm, SiLU, 3x3 conv, scale-shift from the embedding, zero-initialised last
//! conv, 1x1 skip when the channel count changes, optional dropout); a strided 3x3 conv to
//! downsample and nearest x2 + 3x3 conv to upsample at each level, with skip connections;
//! self-attention at the configured levels and in the middle; output GroupNorm -> SiLU ->
//! zero-initialised 3x3 conv, so a fresh network outputs exactly zero.
//!
//! Input: `[noisy target, condition]` concatenated on channels (`[B, 2, R, R]` from two
//! `[B, 1, R, R]`), plus one noise label and one view index per sample. The three views share
//! one network with a learned view embedding added to the time embedding, or get one network each
//! (`per_view_networks`, see [`ViewNets`]). The network knows nothing about the generative
//! formulation: the noise label and the input scaling come from `edm`, `flow` or `consistency`.
//!
//! The config is resolution independent: attention is placed by level (0 = full resolution), the
//! input size only has to be divisible by `2^(levels - 1)`.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{
    Dropout, DropoutConfig, GroupNorm, GroupNormConfig, Initializer, Linear, LinearConfig,
    PaddingConfig2d,
};
use burn::tensor::{DType, Device, Int, Tensor, TensorData, activation};

use hyperdet_kernels::conv2d::conv2d;
use hyperdet_kernels::group_norm::group_norm_act;
use hyperdet_kernels::norm_conv::norm_act_conv;

/// Number of views: 0 = BEV (x, y), 1 = front (y, z), 2 = side (x, z).
pub const VIEWS: usize = 3;
/// View index of the bird's-eye view.
pub const VIEW_BEV: usize = 0;
/// View index of the front view.
pub const VIEW_FRONT: usize = 1;
/// View index of the side view.
pub const VIEW_SIDE: usize = 2;

/// What goes wrong building or running the generative models.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NetError {
    #[error("UNet config: {0}")]
    Config(String),
    #[error("input shape: {0}")]
    Shape(String),
    #[error("view index {0} out of range (0 = BEV, 1 = front, 2 = side)")]
    View(usize),
    #[error("{0}")]
    Argument(String),
}

/// The UNet's hyper-parameters (resolution independent).
#[derive(Config, Debug, PartialEq)]
pub struct UNetConfig {
    /// Channels of the first level (ADM `model_channels`; paper scale 64).
    #[config(default = 64)]
    pub base_channels: usize,
    /// Channel multiplier per level; the number of levels is its length (paper scale
    /// `(1, 1, 2, 2, 4, 4)`).
    #[config(default = "vec![1, 1, 2, 2, 4, 4]")]
    pub channel_mult: Vec<usize>,
    /// ResBlocks per level on the way down (the way up has one more, ADM).
    #[config(default = 2)]
    pub res_blocks: usize,
    /// Levels (0 = full resolution) whose ResBlocks are followed by self-attention. At 512 px
    /// with six levels, levels 4 and 5 run at 32 and 16 px: ADM's "32, 16" (its 256 px models
    /// use 32, 16, 8).
    #[config(default = "vec![4, 5]")]
    pub attention_levels: Vec<usize>,
    /// Self-attention in the middle block (ADM always has it).
    #[config(default = true)]
    pub mid_attention: bool,
    /// Channels per attention head (ADM `num_head_channels` 64); a layer with fewer channels
    /// gets one head.
    #[config(default = 64)]
    pub head_channels: usize,
    /// GroupNorm groups (ADM 32); must divide every level's channel count.
    #[config(default = 32)]
    pub groups: usize,
    /// Dropout in the ResBlocks (ADM 0.0 to 0.3; burn's dropout draws from the global RNG).
    #[config(default = 0.0)]
    pub dropout: f64,
    /// A learned per-view vector added to the time embedding (one network for the three views).
    #[config(default = true)]
    pub view_embedding: bool,
    /// Three separate networks, one per view, instead of one with a view embedding.
    #[config(default = false)]
    pub per_view_networks: bool,
}

impl UNetConfig {
    /// The paper-scale network (to run at 512 px): base 64, mult (1, 1, 2, 2, 4, 4), two
    /// ResBlocks per level, attention at 32 and 16 px, 32 groups.
    pub fn paper() -> Self {
        Self::new()
    }

    /// The CPU smoke network (to run at 32-64 px): base 32, mult (1, 2, 2), two ResBlocks per
    /// level, attention at the lowest level and in the middle, 8 groups.
    pub fn cpu_smoke() -> Self {
        Self::new()
            .with_base_channels(32)
            .with_channel_mult(vec![1, 2, 2])
            .with_attention_levels(vec![2])
            .with_groups(8)
    }

    /// Number of resolution levels.
    pub fn levels(&self) -> usize {
        self.channel_mult.len()
    }

    /// Time-embedding width (ADM: 4 x base channels).
    pub fn embed_channels(&self) -> usize {
        4 * self.base_channels
    }

    /// Heads of an attention layer over `channels` channels.
    pub fn heads(&self, channels: usize) -> usize {
        (channels / self.head_channels).max(1)
    }

    /// Checks the config; every error names the field.
    pub fn validate(&self) -> Result<(), NetError> {
        let bad = |m: String| Err(NetError::Config(m));
        if self.base_channels == 0 || !self.base_channels.is_multiple_of(2) {
            return bad(format!(
                "base_channels = {} must be even and positive (sinusoidal embedding halves)",
                self.base_channels
            ));
        }
        if self.channel_mult.is_empty() || self.channel_mult.contains(&0) {
            return bad(format!(
                "channel_mult = {:?} must be non-empty and positive",
                self.channel_mult
            ));
        }
        if self.res_blocks == 0 {
            return bad("res_blocks must be at least 1".into());
        }
        if self.groups == 0 {
            return bad("groups must be positive".into());
        }
        if self.head_channels == 0 {
            return bad("head_channels must be positive".into());
        }
        for &m in &self.channel_mult {
            let c = m * self.base_channels;
            if !c.is_multiple_of(self.groups) {
                return bad(format!(
                    "groups = {} does not divide {c} channels (base_channels x channel_mult)",
                    self.groups
                ));
            }
            if !c.is_multiple_of(self.heads(c)) {
                return bad(format!(
                    "head_channels = {} does not split {c} channels into whole heads",
                    self.head_channels
                ));
            }
        }
        if let Some(&l) = self.attention_levels.iter().find(|&&l| l >= self.levels()) {
            return bad(format!(
                "attention_levels contains level {l}, the net has {} levels",
                self.levels()
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!("dropout = {} must be in [0, 1)", self.dropout));
        }
        Ok(())
    }

    /// Resolutions the net accepts are multiples of this.
    pub fn resolution_multiple(&self) -> usize {
        1 << (self.levels() - 1)
    }

    /// One network (`per_view_networks` is not looked at: see [`UNetConfig::init_views`]).
    pub fn init(&self, device: &Device) -> Result<UNet, NetError> {
        self.validate()?;
        UNet::new(self, device)
    }

    /// What the config asks for: one shared network, or three (one per view, each without a
    /// view embedding).
    pub fn init_views(&self, device: &Device) -> Result<ViewNets, NetError> {
        self.validate()?;
        let nets = if self.per_view_networks {
            let single = self.clone().with_view_embedding(false);
            (0..VIEWS)
                .map(|_| UNet::new(&single, device))
                .collect::<Result<_, _>>()?
        } else {
            vec![UNet::new(self, device)?]
        };
        Ok(ViewNets { nets })
    }
}

/// The raw network `F(x_in, noise_label; c, view)` every formulation is written against.
pub trait ConditionalNet {
    /// `x`, `cond`: `[B, 1, R, R]`; `noise`: `[B]` noise labels; `views`: B view indices.
    /// Returns `[B, 1, R, R]`.
    fn forward_net(
        &self,
        x: Tensor<4>,
        cond: Tensor<4>,
        noise: Tensor<1>,
        views: &[usize],
    ) -> Result<Tensor<4>, NetError>;
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, zero: bool, d: &Device) -> Conv2d {
    let mut c = Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(k / 2, k / 2, k / 2, k / 2));
    if zero {
        c = c.with_initializer(Initializer::Zeros);
    }
    c.init(d)
}

fn norm(groups: usize, channels: usize, d: &Device) -> GroupNorm {
    // ADM's GroupNorm32 (eps 1e-5, affine).
    GroupNormConfig::new(groups, channels).init(d)
}

/// ADM ResBlock with scale-shift norm: `h = conv(SiLU(GN(x)))`,
/// `h = GN(h) (1 + scale) + shift`, `h = zero_conv(dropout(SiLU(h)))`, `out = skip(x) + h`.
#[derive(Module, Debug)]
pub struct ResBlock {
    pub in_norm: GroupNorm,
    pub in_conv: Conv2d,
    pub emb: Linear,
    pub out_norm: GroupNorm,
    pub dropout: Dropout,
    pub out_conv: Conv2d,
    pub skip: Option<Conv2d>,
}

impl ResBlock {
    fn new(cfg: &UNetConfig, cin: usize, cout: usize, d: &Device) -> Self {
        Self {
            in_norm: norm(cfg.groups, cin, d),
            in_conv: conv(cin, cout, 3, 1, false, d),
            emb: LinearConfig::new(cfg.embed_channels(), 2 * cout).init(d),
            out_norm: norm(cfg.groups, cout, d),
            dropout: DropoutConfig::new(cfg.dropout).init(),
            out_conv: conv(cout, cout, 3, 1, true, d),
            skip: (cin != cout).then(|| conv(cin, cout, 1, 1, false, d)),
        }
    }

    fn forward(&self, x: Tensor<4>, emb: &Tensor<2>) -> Tensor<4> {
        // Each GroupNorm and the convolution reading it are one operation (the activation
        // between them is recomputed in the backward, not kept).
        let h = norm_act_conv(&self.in_norm, x.clone(), None, true, &self.in_conv);
        let [b, c, _, _] = h.dims();
        let e = self
            .emb
            .forward(activation::silu(emb.clone()))
            .reshape([b, 2 * c, 1, 1]);
        let mut ss = e.chunk(2, 1).into_iter();
        let (scale, shift) = (ss.next().unwrap(), ss.next().unwrap());
        let film = Some((scale, shift));
        let h = if self.dropout.prob == 0.0 {
            norm_act_conv(&self.out_norm, h, film, true, &self.out_conv)
        } else {
            let h = group_norm_act(&self.out_norm, h, film, true);
            conv2d(&self.out_conv, self.dropout.forward(h))
        };
        let skip = match &self.skip {
            Some(s) => conv2d(s, x),
            None => x,
        };
        skip + h
    }
}

/// ADM self-attention block: `x + proj(Attention(qkv(GN(x))))`, multi-head, zero-init `proj`.
#[derive(Module, Debug)]
pub struct AttentionBlock {
    pub norm: GroupNorm,
    pub qkv: Conv2d,
    pub proj: Conv2d,
    pub heads: usize,
}

impl AttentionBlock {
    fn new(cfg: &UNetConfig, c: usize, d: &Device) -> Self {
        Self {
            norm: norm(cfg.groups, c, d),
            qkv: conv(c, 3 * c, 1, 1, false, d),
            proj: conv(c, c, 1, 1, true, d),
            heads: cfg.heads(c),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [b, c, h, w] = x.dims();
        let t = h * w;
        let hc = c / self.heads;
        let qkv = norm_act_conv(&self.norm, x.clone(), None, false, &self.qkv);
        let mut it = qkv
            .reshape([b, 3, self.heads, hc, t])
            .chunk(3, 1)
            .into_iter()
            .map(|p| p.reshape([b, self.heads, hc, t]));
        let (q, k, v) = (it.next().unwrap(), it.next().unwrap(), it.next().unwrap());
        // weights[s, t'] = softmax_t'(q_s . k_t' / sqrt(hc)).
        let att = q.swap_dims(2, 3).matmul(k) / (hc as f64).sqrt();
        let att = activation::softmax(att, 3);
        // out[:, s] = sum_t' weights[s, t'] v[:, t'].
        let out = v.matmul(att.swap_dims(2, 3)).reshape([b, c, h, w]);
        x + conv2d(&self.proj, out)
    }
}

/// One block of the encoder or decoder path: a ResBlock (+ attention), a downsampling conv, or
/// an upsampling (nearest x2 + conv).
#[derive(Module, Debug)]
pub struct Block {
    pub res: Option<ResBlock>,
    pub attn: Option<AttentionBlock>,
    pub down: Option<Conv2d>,
    pub up: Option<Conv2d>,
}

impl Block {
    fn forward(&self, mut x: Tensor<4>, emb: &Tensor<2>) -> Tensor<4> {
        if let Some(r) = &self.res {
            x = r.forward(x, emb);
        }
        if let Some(a) = &self.attn {
            x = a.forward(x);
        }
        if let Some(d) = &self.down {
            x = conv2d(d, x);
        }
        if let Some(u) = &self.up {
            x = conv2d(u, upsample_nearest2(x));
        }
        x
    }
}

/// Nearest-neighbour x2 upsampling as a broadcast (differentiable everywhere).
fn upsample_nearest2(x: Tensor<4>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h, 1, w, 1])
        .expand([b, c, h, 2, w, 2])
        .reshape([b, c, 2 * h, 2 * w])
}

/// The conditional UNet.
#[derive(Module, Debug)]
pub struct UNet {
    pub time_fc1: Linear,
    pub time_fc2: Linear,
    /// `[VIEWS, embed]`, added to the time embedding (None: no view conditioning).
    pub view_emb: Option<Param<Tensor<2>>>,
    pub conv_in: Conv2d,
    pub down: Vec<Block>,
    pub mid: Vec<Block>,
    /// Decoder blocks; each one's ResBlock input is the previous output concatenated with the
    /// matching encoder activation.
    pub up: Vec<Block>,
    pub out_norm: GroupNorm,
    pub out_conv: Conv2d,
    pub base_channels: usize,
    pub levels: usize,
}

/// `emb_i = [cos(t f_i), sin(t f_i)]`, `f_i = exp(-ln(10000) i / half)`, `i = 0..half`
/// (ADM `timestep_embedding`): `[B] -> [B, dim]`.
pub fn timestep_embedding(t: Tensor<1>, dim: usize) -> Tensor<2> {
    let half = dim / 2;
    let device = t.device();
    let freqs: Vec<f32> = (0..half)
        .map(|i| (-(10000f64.ln()) * i as f64 / half as f64).exp() as f32)
        .collect();
    let [b] = t.dims();
    let f = Tensor::<1>::from_data(TensorData::new(freqs, [half]), &device).reshape([1, half]);
    let arg = t.reshape([b, 1]) * f;
    Tensor::cat(vec![arg.clone().cos(), arg.sin()], 1)
}

impl UNet {
    fn new(cfg: &UNetConfig, d: &Device) -> Result<Self, NetError> {
        let base = cfg.base_channels;
        let emb = cfg.embed_channels();
        let attn = |level: usize, c: usize| {
            cfg.attention_levels
                .contains(&level)
                .then(|| AttentionBlock::new(cfg, c, d))
        };
        let mut ch = base * cfg.channel_mult[0];
        let conv_in = conv(2, ch, 3, 1, false, d);
        let mut skip_ch = vec![ch];
        let mut down = Vec::new();
        for (level, &m) in cfg.channel_mult.iter().enumerate() {
            for _ in 0..cfg.res_blocks {
                let out = base * m;
                down.push(Block {
                    res: Some(ResBlock::new(cfg, ch, out, d)),
                    attn: attn(level, out),
                    down: None,
                    up: None,
                });
                ch = out;
                skip_ch.push(ch);
            }
            if level + 1 < cfg.levels() {
                down.push(Block {
                    res: None,
                    attn: None,
                    down: Some(conv(ch, ch, 3, 2, false, d)),
                    up: None,
                });
                skip_ch.push(ch);
            }
        }
        let mid = vec![
            Block {
                res: Some(ResBlock::new(cfg, ch, ch, d)),
                attn: cfg.mid_attention.then(|| AttentionBlock::new(cfg, ch, d)),
                down: None,
                up: None,
            },
            Block {
                res: Some(ResBlock::new(cfg, ch, ch, d)),
                attn: None,
                down: None,
                up: None,
            },
        ];
        let mut up = Vec::new();
        for (level, &m) in cfg.channel_mult.iter().enumerate().rev() {
            for i in 0..=cfg.res_blocks {
                let out = base * m;
                let s = skip_ch.pop().expect("one skip per encoder block");
                up.push(Block {
                    res: Some(ResBlock::new(cfg, ch + s, out, d)),
                    attn: attn(level, out),
                    down: None,
                    up: (level > 0 && i == cfg.res_blocks).then(|| conv(out, out, 3, 1, false, d)),
                });
                ch = out;
            }
        }
        let view_emb = cfg.view_embedding.then(|| {
            // Like a fresh nn.Embedding: N(0, 1) rows.
            Param::from_tensor(Tensor::random(
                [VIEWS, emb],
                burn::tensor::Distribution::Normal(0.0, 1.0),
                d,
            ))
        });
        Ok(Self {
            time_fc1: LinearConfig::new(base, emb).init(d),
            time_fc2: LinearConfig::new(emb, emb).init(d),
            view_emb,
            conv_in,
            down,
            mid,
            up,
            out_norm: norm(cfg.groups, ch, d),
            out_conv: conv(ch, 1, 3, 1, true, d),
            base_channels: base,
            levels: cfg.levels(),
        })
    }

    fn check(
        &self,
        x: &Tensor<4>,
        cond: &Tensor<4>,
        noise: &Tensor<1>,
        views: &[usize],
    ) -> Result<(), NetError> {
        let [b, c, h, w] = x.dims();
        let m = 1usize << (self.levels - 1);
        if c != 1 || h != w || h == 0 || h % m != 0 {
            return Err(NetError::Shape(format!(
                "noisy target is [{b}, {c}, {h}, {w}], want [B, 1, R, R] with R a positive multiple of {m}"
            )));
        }
        if cond.dims() != [b, 1, h, w] {
            return Err(NetError::Shape(format!(
                "condition is {:?}, the noisy target [{b}, 1, {h}, {w}]",
                cond.dims()
            )));
        }
        if noise.dims() != [b] || views.len() != b {
            return Err(NetError::Shape(format!(
                "batch {b} with {} noise labels and {} view indices",
                noise.dims()[0],
                views.len()
            )));
        }
        if let Some(&v) = views.iter().find(|&&v| v >= VIEWS) {
            return Err(NetError::View(v));
        }
        Ok(())
    }

    /// The embedding of the noise labels (and views): `[B, 4 base]`.
    fn embedding(&self, noise: Tensor<1>, views: &[usize]) -> Tensor<2> {
        let device = noise.device();
        let t = timestep_embedding(noise, self.base_channels);
        let mut e = self
            .time_fc2
            .forward(activation::silu(self.time_fc1.forward(t)));
        if let Some(v) = &self.view_emb {
            let idx: Vec<i64> = views.iter().map(|&v| v as i64).collect();
            let idx = Tensor::<1, Int>::from_data(
                TensorData::new(idx, [views.len()]),
                (&device, DType::I64),
            );
            e = e + v.val().select(0, idx);
        }
        e
    }
}

impl ConditionalNet for UNet {
    fn forward_net(
        &self,
        x: Tensor<4>,
        cond: Tensor<4>,
        noise: Tensor<1>,
        views: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        self.check(&x, &cond, &noise, views)?;
        let emb = self.embedding(noise, views);
        let mut h = conv2d(&self.conv_in, Tensor::cat(vec![x, cond], 1));
        let mut skips = vec![h.clone()];
        for b in &self.down {
            h = b.forward(h, &emb);
            skips.push(h.clone());
        }
        for b in &self.mid {
            h = b.forward(h, &emb);
        }
        for b in &self.up {
            let s = skips.pop().expect("one skip per encoder block");
            h = b.forward(Tensor::cat(vec![h, s], 1), &emb);
        }
        Ok(norm_act_conv(&self.out_norm, h, None, true, &self.out_conv))
    }
}

/// The generator as the config asks for it: one shared network (with its view embedding) or
/// one network per view; a batch may mix views either way.
#[derive(Module, Debug)]
pub struct ViewNets {
    pub nets: Vec<UNet>,
}

impl ConditionalNet for ViewNets {
    fn forward_net(
        &self,
        x: Tensor<4>,
        cond: Tensor<4>,
        noise: Tensor<1>,
        views: &[usize],
    ) -> Result<Tensor<4>, NetError> {
        if self.nets.len() == 1 {
            return self.nets[0].forward_net(x, cond, noise, views);
        }
        if let Some(&v) = views.iter().find(|&&v| v >= self.nets.len()) {
            return Err(NetError::View(v));
        }
        if views.len() != x.dims()[0] {
            return Err(NetError::Shape(format!(
                "batch {} with {} view indices",
                x.dims()[0],
                views.len()
            )));
        }
        let device = x.device();
        let index = |v: Vec<i64>| {
            let n = v.len();
            Tensor::<1, Int>::from_data(TensorData::new(v, [n]), (&device, DType::I64))
        };
        // Run each net on its rows, then put the rows back in batch order.
        let mut outs = Vec::new();
        let mut order = Vec::new();
        for (v, net) in self.nets.iter().enumerate() {
            let rows: Vec<i64> = (0..views.len())
                .filter(|&i| views[i] == v)
                .map(|i| i as i64)
                .collect();
            if rows.is_empty() {
                continue;
            }
            let n = rows.len();
            order.extend(rows.iter().copied());
            let idx = index(rows);
            outs.push(net.forward_net(
                x.clone().select(0, idx.clone()),
                cond.clone().select(0, idx.clone()),
                noise.clone().select(0, idx),
                &vec![v; n],
            )?);
        }
        let mut inverse = vec![0i64; order.len()];
        for (pos, &row) in order.iter().enumerate() {
            inverse[row as usize] = pos as i64;
        }
        Ok(Tensor::cat(outs, 0).select(0, index(inverse)))
    }
}
