//! Analytic cost of one denoiser evaluation of the [`UNet`](crate::unet::UNet) (paper Sec. 4.5
//! reports 2.49e4 GFLOPs for the 40-step teacher and 3.15e2 for the one-step student), counted
//! from the layer shapes of a [`UNetConfig`] at an input resolution.
//!
//! Convention: 1 multiply-accumulate = 2 FLOPs. Counted per sample (one view):
//! - conv `k x k`, `cin -> cout`, output `H x W`: `2 cin k^2 cout H W` (bias adds not counted);
//! - linear `n -> m`: `2 n m`;
//! - attention over `T = H W` positions and `C` channels: `2 T^2 C` for `Q^T K` and `2 T^2 C`
//!   for `V A^T` (the qkv and output projections are 1x1 convs, counted as convs; softmax not);
//! - optionally the norms: [`NORM_FLOPS_PER_ELEMENT`] per normalised element.
//!
//! Activations, additions, concatenations and nearest upsampling are not counted. The walk
//! mirrors `UNet::new` block for block and also counts parameters, which a test holds against
//! the built module's `num_params()`.

use crate::unet::{NetError, UNetConfig, VIEWS};

/// GroupNorm per element: mean (1 add), variance (sub, mul, add), normalise (1 mul by the
/// precomputed 1/std), affine (mul, add).
pub const NORM_FLOPS_PER_ELEMENT: u64 = 7;

/// FLOPs of one evaluation by layer kind, and the parameters of one network.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NetCost {
    pub conv: u64,
    pub linear: u64,
    pub attention: u64,
    /// 0 unless norms were asked for.
    pub norm: u64,
    pub params: u64,
}

impl NetCost {
    /// All counted FLOPs per sample.
    pub fn flops(&self) -> u64 {
        self.conv + self.linear + self.attention + self.norm
    }

    /// In GFLOPs (1e9).
    pub fn gflops(&self) -> f64 {
        self.flops() as f64 * 1e-9
    }
}

struct Walk<'a> {
    cfg: &'a UNetConfig,
    norms: bool,
    cost: NetCost,
}

impl Walk<'_> {
    fn conv(&mut self, cin: u64, cout: u64, k: u64, out_res: u64) {
        self.cost.conv += 2 * cin * k * k * cout * out_res * out_res;
        self.cost.params += cin * k * k * cout + cout;
    }

    fn linear(&mut self, n: u64, m: u64) {
        self.cost.linear += 2 * n * m;
        self.cost.params += n * m + m;
    }

    fn norm(&mut self, c: u64, res: u64) {
        if self.norms {
            self.cost.norm += NORM_FLOPS_PER_ELEMENT * c * res * res;
        }
        self.cost.params += 2 * c;
    }

    fn res_block(&mut self, cin: u64, cout: u64, res: u64) {
        let emb = self.cfg.embed_channels() as u64;
        self.norm(cin, res);
        self.conv(cin, cout, 3, res);
        self.linear(emb, 2 * cout);
        self.norm(cout, res);
        self.conv(cout, cout, 3, res);
        if cin != cout {
            self.conv(cin, cout, 1, res);
        }
    }

    fn attention(&mut self, c: u64, res: u64) {
        let t = res * res;
        self.norm(c, res);
        self.conv(c, 3 * c, 1, res);
        self.cost.attention += 2 * 2 * t * t * c;
        self.conv(c, c, 1, res);
    }
}

/// Cost of one evaluation of one network at `resolution` px (per sample), norms optional.
pub fn unet_cost(
    cfg: &UNetConfig,
    resolution: usize,
    include_norms: bool,
) -> Result<NetCost, NetError> {
    cfg.validate()?;
    let m = cfg.resolution_multiple();
    if resolution == 0 || !resolution.is_multiple_of(m) {
        return Err(NetError::Shape(format!(
            "resolution {resolution} is not a positive multiple of {m}"
        )));
    }
    let mut w = Walk {
        cfg,
        norms: include_norms,
        cost: NetCost::default(),
    };
    let base = cfg.base_channels as u64;
    let emb = cfg.embed_channels() as u64;
    let levels = cfg.levels();
    let res_at = |level: usize| (resolution >> level) as u64;
    // Time embedding and the view table.
    w.linear(base, emb);
    w.linear(emb, emb);
    if cfg.view_embedding {
        w.cost.params += VIEWS as u64 * emb;
    }
    let mut ch = base * cfg.channel_mult[0] as u64;
    w.conv(2, ch, 3, res_at(0));
    let mut skips = vec![ch];
    for (level, &mult) in cfg.channel_mult.iter().enumerate() {
        for _ in 0..cfg.res_blocks {
            let out = base * mult as u64;
            w.res_block(ch, out, res_at(level));
            if cfg.attention_levels.contains(&level) {
                w.attention(out, res_at(level));
            }
            ch = out;
            skips.push(ch);
        }
        if level + 1 < levels {
            w.conv(ch, ch, 3, res_at(level + 1));
            skips.push(ch);
        }
    }
    let low = res_at(levels - 1);
    w.res_block(ch, ch, low);
    if cfg.mid_attention {
        w.attention(ch, low);
    }
    w.res_block(ch, ch, low);
    for (level, &mult) in cfg.channel_mult.iter().enumerate().rev() {
        for i in 0..=cfg.res_blocks {
            let out = base * mult as u64;
            let s = skips.pop().expect("one skip per encoder block");
            w.res_block(ch + s, out, res_at(level));
            if cfg.attention_levels.contains(&level) {
                w.attention(out, res_at(level));
            }
            if level > 0 && i == cfg.res_blocks {
                w.conv(out, out, 3, res_at(level - 1));
            }
            ch = out;
        }
    }
    w.norm(ch, res_at(0));
    w.conv(ch, 1, 3, res_at(0));
    Ok(w.cost)
}
