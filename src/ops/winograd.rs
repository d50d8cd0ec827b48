//! 3x3 convolutions (stride 1, one cell of padding of any mode) by Winograd's minimal filtering
//! F(T x T, 3 x 3) over channel-first maps: a tile of T x T output cells is
//! `A^T [ (G g G^T) . (B^T d B) ] A` over its (T + 2)^2 input patch d, and the element-wise
//! products, summed over input channels, are E = (T + 2)^2 GEMMs [tiles, C_in] x [C_in, C_out].
//! Three steps: the input transform (`winograd_input.wgsl`), the E products as one batched GEMM
//! ([`gemm::gemm_batched`], static weights transformed once at build, weights a frame writes by
//! `winograd_weights.wgsl` in the step's prelude), the output transform with the conv's
//! epilogue (`conv3x3_winograd.wgsl`). F(2x2) multiplies 2.25x less than the direct
//! sum, F(4x4) 4x less, for larger transforms and a larger f32 error (its points 0, +-1, +-2
//! and constants up to 1/24; held to the CPU reference by the kernel tests).
//!
//! Candidates of `ops::conv::conv3x3` for the decoder's and heads' convs (static weights) and
//! CoMoE's conv of the generated kernel (weights a frame writes, reflect padding, the residual):
//! one weight set, no upsampling; and of `ops::conv2d` for the camera encoder's 3x3 stride-1
//! convs (a batch of images, ResNet's channel-blocked maps or FAX's channel-first ones, what the
//! output held added before ReLU: [`winograd_conv`]). The tuner measures them against the direct
//! kernels: on lavapipe (Zen 5 EPYC, Mesa 25) F(4x4) won ResNet's layers 1 to 3 and FAX's
//! 128-channel convs (3.8-4.3 against 5.5 ms at 128 channels, 16 x 16, 4 images; 2.3 against
//! 4.7-5.3 at 256, 8 x 8).

use super::conv::{ConvFlags, ConvShape, PaddingMode};
use super::gemm::{self, GemmWeight};
use super::kernels::Candidate;
use crate::error::{Error, Result};
use crate::gpu::{Defines, GpuContext, ShaderSource, Step, Tensor};

/// Which minimal filtering: output tiles of 2 x 2 or 4 x 4 cells.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tile {
    F2,
    F4,
}

/// G of F(2x2, 3x3) (4 x 3) and of F(4x4, 3x3) (6 x 3), Lavin and Gray's.
const G2: [[f64; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];
const G4: [[f64; 3]; 6] = [
    [0.25, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];
/// B^T (N x N) and A^T (T x N), as the shaders write them out.
const BT2: [[f64; 4]; 4] = [
    [1.0, 0.0, -1.0, 0.0],
    [0.0, 1.0, 1.0, 0.0],
    [0.0, -1.0, 1.0, 0.0],
    [0.0, 1.0, 0.0, -1.0],
];
const AT2: [[f64; 4]; 2] = [[1.0, 1.0, 1.0, 0.0], [0.0, 1.0, -1.0, -1.0]];
const BT4: [[f64; 6]; 6] = [
    [4.0, 0.0, -5.0, 0.0, 1.0, 0.0],
    [0.0, -4.0, -4.0, 1.0, 1.0, 0.0],
    [0.0, 4.0, -4.0, -1.0, 1.0, 0.0],
    [0.0, -2.0, -1.0, 2.0, 1.0, 0.0],
    [0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
    [0.0, 4.0, 0.0, -5.0, 0.0, 1.0],
];
const AT4: [[f64; 6]; 4] = [
    [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    [0.0, 1.0, -1.0, 2.0, -2.0, 0.0],
    [0.0, 1.0, 1.0, 4.0, 4.0, 0.0],
    [0.0, 1.0, -1.0, 8.0, -8.0, 1.0],
];

impl Tile {
    /// The tile of candidate `kernel`, if it is a Winograd one.
    pub fn of(kernel: &str) -> Option<Tile> {
        if kernel == ShaderSource::CONV3X3_WINOGRAD.name {
            Some(Tile::F2)
        } else if kernel == ShaderSource::CONV3X3_WINOGRAD_F4.name {
            Some(Tile::F4)
        } else {
            None
        }
    }

    /// The candidate's kernel (its last step's shader).
    pub fn source(self) -> &'static ShaderSource {
        match self {
            Tile::F2 => &ShaderSource::CONV3X3_WINOGRAD,
            Tile::F4 => &ShaderSource::CONV3X3_WINOGRAD_F4,
        }
    }

    /// Output cells along a tile's side (T).
    pub fn cells(self) -> usize {
        match self {
            Tile::F2 => 2,
            Tile::F4 => 4,
        }
    }

    /// Input cells along a patch's side (N = T + 2).
    pub fn side(self) -> usize {
        self.cells() + 2
    }

    /// Element-wise products per tile (E = N * N): the batch of the GEMM.
    pub fn products(self) -> usize {
        self.side() * self.side()
    }

    fn g(self, a: usize, k: usize) -> f64 {
        match self {
            Tile::F2 => G2[a][k],
            Tile::F4 => G4[a][k],
        }
    }

    fn bt(self, a: usize, k: usize) -> f64 {
        match self {
            Tile::F2 => BT2[a][k],
            Tile::F4 => BT4[a][k],
        }
    }

    fn at(self, a: usize, k: usize) -> f64 {
        match self {
            Tile::F2 => AT2[a][k],
            Tile::F4 => AT4[a][k],
        }
    }

    /// Tiles along (rows, columns) of an output map of `height` x `width`.
    pub fn grid(self, height: usize, width: usize) -> (usize, usize) {
        (height.div_ceil(self.cells()), width.div_ceil(self.cells()))
    }
}

/// U = G g G^T for every (input, output) channel pair of weights in the 3x3 kernels' layout
/// ([`super::conv::kernel_layout`]: [ky, kx, in, out]), as the batched GEMM reads B:
/// [E, in, out], computed in f64 and rounded once. Element (a, b) of U is the sum over the taps
/// of `G[a][ky] G[b][kx] g[ky][kx]`: a plane of U is nine weighted planes of the weights, made
/// plane by plane on the host's cores (ResNet's layer3 at F(4x4): 36 planes of 65,536 pairs, at
/// every build of the camera encoder).
pub fn transform_weights(
    tile: Tile,
    w: &[f32],
    in_channels: usize,
    out_channels: usize,
) -> Vec<f32> {
    let (n, pair) = (tile.side(), in_channels * out_channels);
    assert_eq!(
        w.len(),
        9 * pair,
        "3x3 weights of {in_channels} -> {out_channels}"
    );
    let mut u = vec![0.0f32; n * n * pair];
    if pair == 0 {
        return u;
    }
    let plane = |e: usize, out: &mut [f32]| {
        let (a, b) = (e / n, e % n);
        let coef: [f64; 9] = std::array::from_fn(|t| tile.g(a, t / 3) * tile.g(b, t % 3));
        for (j, o) in out.iter_mut().enumerate() {
            let mut v = 0.0f64;
            for (t, c) in coef.iter().enumerate() {
                v += c * w[t * pair + j] as f64;
            }
            *o = v as f32;
        }
    };
    let threads = std::thread::available_parallelism().map_or(1, |t| t.get());
    let per = (n * n).div_ceil(threads);
    std::thread::scope(|scope| {
        for (k, chunk) in u.chunks_mut(per * pair).enumerate() {
            let plane = &plane;
            scope.spawn(move || {
                for (p, out) in chunk.chunks_mut(pair).enumerate() {
                    plane(k * per + p, out);
                }
            });
        }
    });
    u
}

/// CPU reference of the algorithm itself (f64, the transforms as matrices): the conv of
/// `x` [C_in, H, W] with `w` [C_out, C_in, 3, 3] (PyTorch's layout), zero padding, no bias.
/// Equal to the direct sum up to rounding: the unit test holds the transforms' constants to it.
pub fn winograd_ref(
    tile: Tile,
    x: &[f32],
    w: &[f32],
    (in_channels, out_channels): (usize, usize),
    (height, width): (usize, usize),
) -> Vec<f32> {
    let (t, n) = (tile.cells(), tile.side());
    let (tiles_h, tiles_w) = tile.grid(height, width);
    let mut out = vec![0.0f32; out_channels * height * width];
    let sandwich = |m: &dyn Fn(usize, usize) -> f64, rows: usize, d: &[f64], k: usize| {
        // M d M^T for M (rows x k), d (k x k)
        let mut r = vec![0.0f64; rows * rows];
        for a in 0..rows {
            for b in 0..rows {
                r[a * rows + b] = (0..k)
                    .flat_map(|i| (0..k).map(move |j| (i, j)))
                    .map(|(i, j)| m(a, i) * d[i * k + j] * m(b, j))
                    .sum();
            }
        }
        r
    };
    for ty in 0..tiles_h {
        for tx in 0..tiles_w {
            // The transformed patches of every input channel.
            let v: Vec<Vec<f64>> = (0..in_channels)
                .map(|i| {
                    let d: Vec<f64> = (0..n * n)
                        .map(|k| {
                            let r = (ty * t + k / n) as isize - 1;
                            let c = (tx * t + k % n) as isize - 1;
                            let inside = (0..height as isize).contains(&r)
                                && (0..width as isize).contains(&c);
                            if inside {
                                x[(i * height + r as usize) * width + c as usize] as f64
                            } else {
                                0.0
                            }
                        })
                        .collect();
                    sandwich(&|a, k| tile.bt(a, k), n, &d, n)
                })
                .collect();
            for o in 0..out_channels {
                let mut m = vec![0.0f64; n * n];
                for (i, vi) in v.iter().enumerate() {
                    let g: Vec<f64> = (0..9)
                        .map(|k| w[(o * in_channels + i) * 9 + k] as f64)
                        .collect();
                    let u = sandwich(&|a, k| tile.g(a, k), n, &g, 3);
                    for e in 0..n * n {
                        m[e] += u[e] * vi[e];
                    }
                }
                let y = sandwich(&|a, k| tile.at(a, k), t, &m, n);
                for (k, v) in y.iter().enumerate() {
                    let (r, c) = (ty * t + k / t, tx * t + k % t);
                    if r < height && c < width {
                        out[(o * height + r) * width + c] = *v as f32;
                    }
                }
            }
        }
    }
    out
}

/// Whether the Winograd candidates can run a conv of `shape` with `flags`, the weights on the
/// host where `host_weights`: one weight set, no upsampling, input channels a multiple of 4,
/// and weights they can transform (static ones on the host, or any a frame writes, on the GPU);
/// any padding mode, the residual.
pub fn applies(shape: &ConvShape, flags: ConvFlags, host_weights: bool) -> bool {
    (host_weights || flags.per_frame_weights)
        && shape.sets == 1
        && !flags.upsample
        && shape.in_channels.is_multiple_of(4)
}

crate::kernel_params! {
    /// Both transforms' parameters (`winograd_common.wgsl`).
    struct Params {
        channels: u32,
        height: u32,
        width: u32,
        tiles_w: u32,
        tiles: u32,
        products: u32,
        cells: u32,
        flags: u32,
        images: u32,
        _pad: [u32; 3],
    }
}

/// The flag bits of `conv3x3_winograd.wgsl` (a unit test holds them to its `const` lines).
pub const FLAGS: [(&str, u32); 4] = [
    ("FLAG_BIAS", 1),
    ("FLAG_RELU", 2),
    ("FLAG_RESIDUAL", 4),
    ("FLAG_ADD", 8),
];

/// A 3x3 conv (stride 1, one cell of padding) as the Winograd steps run it: a batch of maps,
/// their layout, and what follows the product (the bias is added where one is given).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WinogradConv {
    pub images: usize,
    pub in_channels: usize,
    /// A multiple of 4.
    pub out_channels: usize,
    pub height: usize,
    pub width: usize,
    /// Both maps channel-blocked ([images, C / 4, H, W] vec4s), else channel-first.
    pub blocked: bool,
    pub padding: PaddingMode,
    pub relu: bool,
    /// The input map added after the activation (CoMoE's F_res = F_c + conv(F_c)).
    pub residual: bool,
    /// What the output buffer holds added before the activation (a ResNet block's identity).
    pub add: bool,
}

crate::kernel_params! {
    /// The weight transform's parameters (`winograd_weights.wgsl`).
    struct WeightParams {
        pairs: u32,
        side: u32,
        _pad: [u32; 2],
    }
}

/// Invocations per workgroup of both transforms.
const WORKGROUP: usize = 64;

/// The step of the Winograd conv `tile` for `shape` (see [`applies`]): `out` [C_out, H, W] =
/// conv of `x` [C_in, H, W] (padded per `flags`) with the weights (in the 3x3 kernels' layout,
/// C_out padded to 4s: `host`'s copy where they are static, else `weights` as the frame writes
/// them), the bias where given, ReLU and the residual per `flags`; a set `enabled` says is off
/// writes zeros (or the input, with the residual).
pub fn conv3x3_winograd(
    ctx: &GpuContext,
    label: &str,
    tile: Tile,
    (shape, flags): (ConvShape, ConvFlags),
    x: &Tensor,
    (weights, host, enabled, bias): (&Tensor, Option<&[f32]>, &Tensor, Option<&Tensor>),
    out: &Tensor,
) -> Result<Step> {
    if !applies(&shape, flags, host.is_some()) {
        return Err(Error::Kernel(format!(
            "{label}: Winograd takes no conv {shape:?} {flags:?} (weights on the host: {})",
            host.is_some()
        )));
    }
    let conv = WinogradConv {
        images: 1,
        in_channels: shape.in_channels,
        out_channels: shape.out_channels,
        height: shape.height,
        width: shape.width,
        blocked: false,
        padding: flags.padding,
        relu: flags.relu,
        residual: flags.residual,
        add: false,
    };
    let weights = match host {
        Some(host) => WinogradWeights::Host(host),
        None => WinogradWeights::PerFrame(weights),
    };
    winograd_conv(ctx, label, tile, conv, x, (weights, enabled, bias), out)
}

/// Where a Winograd conv's weights come from (the 3x3 kernels' layout, [ky, kx, in, out]).
#[derive(Clone, Copy)]
pub enum WinogradWeights<'a> {
    /// Static, on the host: transformed at build.
    Host(&'a [f32]),
    /// Written by each frame: transformed on the GPU before the products, each frame.
    PerFrame(&'a Tensor),
}

/// The steps of the Winograd conv `tile` of `conv`: the transforms and the products are one
/// step (the weight transform of a frame's weights, the input transform and the GEMM its
/// prelude), their scratch shared with every other Winograd conv (`GpuContext::scratch`: the
/// tiles and products live only within the step's dispatches). `enabled` `[1]` (a set
/// that is off writes zeros, or the input with the residual), `bias` `[C_out]` where given.
pub fn winograd_conv(
    ctx: &GpuContext,
    label: &str,
    tile: Tile,
    conv: WinogradConv,
    x: &Tensor,
    (weights, enabled, bias): (WinogradWeights, &Tensor, Option<&Tensor>),
    out: &Tensor,
) -> Result<Step> {
    let (cin, cout) = (conv.in_channels, conv.out_channels);
    if !cin.is_multiple_of(4) || !cout.is_multiple_of(4) || conv.images == 0 {
        return Err(Error::Kernel(format!(
            "{label}: Winograd takes no conv {conv:?} (channels multiples of 4)"
        )));
    }
    let area = conv.height * conv.width;
    x.expect_len(label, "x", conv.images * cin * area)?;
    out.expect_len(label, "out", conv.images * cout * area)?;
    let (th, tw) = tile.grid(conv.height, conv.width);
    let tiles = th * tw;
    let rows = conv.images * tiles;
    let e = tile.products();
    let v = ctx.scratch("winograd V", &[e, rows, cin]);
    let m = ctx.scratch("winograd M", &[e, rows, cout]);
    let f4 = tile == Tile::F4;
    let defines = Defines::new()
        .set("T", tile.cells())
        .set("F4", f4)
        .set("BLOCKED", conv.blocked);
    // U: transformed now where the host holds the weights, else by a step before the input
    // transform each frame (after the frame has written them).
    let mut prelude = Vec::new();
    let u = match weights {
        WinogradWeights::Host(host) => {
            if host.len() != 9 * cin * cout {
                return Err(Error::Kernel(format!(
                    "{label}: {} host weights for a 3x3 conv of {cin} -> {cout}",
                    host.len()
                )));
            }
            GemmWeight::batched(
                ctx,
                &format!("{label}: winograd U"),
                &transform_weights(tile, host, cin, cout),
                e,
                cin,
                cout,
            )
        }
        WinogradWeights::PerFrame(weights) => {
            weights.expect_len(label, "weights", 9 * cin * cout)?;
            let u = ctx.tensor(&format!("{label}: winograd U"), &[e, cin, cout]);
            let pairs = cin * cout / 4;
            prelude.push(Step::build_bound(
                ctx,
                format!("{label}: winograd weights"),
                &ShaderSource::WINOGRAD_WEIGHTS,
                &defines,
                &WeightParams {
                    pairs: pairs as u32,
                    side: tile.side() as u32,
                    _pad: [0; 2],
                },
                &[("g", weights.buffer().into()), ("u", u.buffer().into())],
                super::grid_1d(pairs, WORKGROUP),
            )?);
            GemmWeight::batched_maps(u.buffer(), e, cin, cout)
        }
    };
    let geometry = |channels: usize| Params {
        channels: channels as u32,
        height: conv.height as u32,
        width: conv.width as u32,
        tiles_w: tw as u32,
        tiles: tiles as u32,
        products: e as u32,
        cells: (tile.cells() * tile.cells()) as u32,
        flags: 0,
        images: conv.images as u32,
        _pad: [0; 3],
    };
    // The input transform's flags: the padding mode (its code in conv3x3_common.wgsl's bits).
    let padding = conv.padding.code();
    let input = Step::build_bound(
        ctx,
        format!("{label}: winograd input"),
        &ShaderSource::WINOGRAD_INPUT,
        &defines,
        &Params {
            flags: padding,
            ..geometry(cin)
        },
        &[("x", x.buffer().into()), ("v", v.buffer().into())],
        super::grid_1d(rows * cin / 4, WORKGROUP),
    )?;
    let kernel: Candidate = gemm::batched_kernel(ctx);
    let products = gemm::gemm_batched(
        ctx,
        &format!("{label}: winograd products"),
        (&v, &u, &m),
        e,
        kernel,
    )?
    // Counted once, as the direct conv's, by the op (ops::conv, ops::conv2d).
    .with_flops(0);
    let t = super::FlagTable(&FLAGS);
    let params = Params {
        flags: t.bit(bias.is_some(), "FLAG_BIAS")
            | t.bit(conv.relu, "FLAG_RELU")
            | t.bit(conv.residual, "FLAG_RESIDUAL")
            | t.bit(conv.add, "FLAG_ADD"),
        ..geometry(cout)
    };
    let bias = bias.map_or(ctx.unused(), |b| b.buffer());
    let output = Step::build_bound(
        ctx,
        label,
        tile.source(),
        &defines,
        &params,
        &[
            ("m", m.buffer().into()),
            ("bias", bias.into()),
            ("enabled", enabled.buffer().into()),
            ("out", out.buffer().into()),
            ("x", x.buffer().into()),
        ],
        super::grid_1d(rows * cout / 4, WORKGROUP),
    )?;
    prelude.extend([input, products]);
    Ok(output.after(prelude))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flag_table_is_the_shaders() {
        super::super::conv::assert_flags_are_the_shaders(
            include_str!("../../shaders/conv3x3_winograd.wgsl"),
            &FLAGS,
        );
    }

    /// The transforms' constants: F(2x2) and F(4x4) against the direct sum, on maps whose
    /// sides are not multiples of the tile (ragged edge tiles).
    #[test]
    fn both_tiles_compute_the_direct_convolution() {
        let (cin, cout, h, w) = (3, 2, 7, 5);
        let mut seed = 7u32;
        let mut rand = || {
            seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
            (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        };
        let x: Vec<f32> = (0..cin * h * w).map(|_| rand()).collect();
        let wt: Vec<f32> = (0..cout * cin * 9).map(|_| rand()).collect();
        let direct = super::super::conv::conv3x3_ref(
            &x,
            &wt,
            None,
            &[1.0],
            cin,
            cout,
            h,
            w,
            ConvFlags::default(),
        );
        for tile in [Tile::F2, Tile::F4] {
            let ours = winograd_ref(tile, &x, &wt, (cin, cout), (h, w));
            let worst = ours
                .iter()
                .zip(&direct)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            assert!(worst < 1e-5, "{tile:?}: {worst} off the direct sum");
        }
    }

    /// The weight transform in the kernels' layout is the reference's G g G^T.
    #[test]
    fn the_weight_transform_reads_the_kernel_layout() {
        let (cin, cout) = (2, 4);
        let torch: Vec<f32> = (0..cout * cin * 9)
            .map(|i| (i as f32 * 0.37).sin())
            .collect();
        let layout = super::super::conv::kernel_layout(cin, cout, cout);
        let kernel: Vec<f32> = layout.iter().map(|i| torch[i.unwrap()]).collect();
        let u = transform_weights(Tile::F4, &kernel, cin, cout);
        // (o, i) = (3, 1), element (a, b) = (2, 5): sum G[2][ky] g[ky][kx] G[5][kx].
        let (o, i, a, b) = (3, 1, 2, 5);
        let want: f64 = (0..3)
            .flat_map(|ky| (0..3).map(move |kx| (ky, kx)))
            .map(|(ky, kx)| G4[a][ky] * torch[(o * cin + i) * 9 + ky * 3 + kx] as f64 * G4[b][kx])
            .sum();
        let got = u[(a * 6 + b) * cin * cout + i * cout + o];
        assert!((got as f64 - want).abs() < 1e-6, "{got} against {want}");
    }
}
