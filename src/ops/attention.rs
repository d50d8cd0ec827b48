//! Window and grid attention of SwapFusion (`shaders/attention.wgsl`).

use super::kernels::{choose_measured, push_with_texel_twin, subgroup_size, Candidate};
use super::texels::{static_texels, window_grid, window_texels_of, Window};
use crate::error::Result;
use crate::gpu::{Binding, Defines, GpuContext, ShaderSource, Step, Tensor, TexelFormat};

/// How a group gathers its cells (docs/numerics.md section 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Partition {
    /// Group (X, Y) holds rows X*ws + w1, columns Y*ws + w2: local windows.
    Window,
    /// Group (X, Y) holds rows w1*(H/ws) + X, columns w2*(W/ws) + Y: a dilated, global grid.
    Grid,
}

#[derive(Clone, Copy, Debug)]
pub struct AttentionShape {
    pub agents: usize,
    pub height: usize,
    pub width: usize,
    pub window: usize,
    pub heads: usize,
    pub dim_head: usize,
    pub partition: Partition,
}

impl AttentionShape {
    pub fn channels(&self) -> usize {
        self.heads * self.dim_head
    }
    pub fn tokens_per_group(&self) -> usize {
        self.agents * self.window * self.window
    }
    pub fn groups(&self) -> usize {
        (self.height / self.window) * (self.width / self.window)
    }
    /// Rows of the relative-position table: (2L-1)(2ws-1)^2.
    pub fn table_rows(&self) -> usize {
        (2 * self.agents - 1) * (2 * self.window - 1).pow(2)
    }

    /// The map row (in `[L*H*W]`) of token `t` of group `g`.
    pub fn token_row(&self, g: usize, t: usize) -> usize {
        let ws = self.window;
        let (l, w1, w2) = (t / (ws * ws), (t % (ws * ws)) / ws, t % ws);
        let (gx, gy) = (g / (self.width / ws), g % (self.width / ws));
        let (r, c) = match self.partition {
            Partition::Window => (gx * ws + w1, gy * ws + w2),
            Partition::Grid => (w1 * (self.height / ws) + gx, w2 * (self.width / ws) + gy),
        };
        (l * self.height + r) * self.width + c
    }

    /// Index into the bias table for query token i and key token j, as the official
    /// `relative_position_index` buffer holds it.
    pub fn relative_index(&self, i: usize, j: usize) -> usize {
        let ws = self.window as isize;
        let area = ws * ws;
        let span = 2 * ws - 1;
        let (i, j) = (i as isize, j as isize);
        let (li, w1i, w2i) = (i / area, (i % area) / ws, i % ws);
        let (lj, w1j, w2j) = (j / area, (j % area) / ws, j % ws);
        let l = self.agents as isize;
        ((li - lj + l - 1) * span * span + (w1i - w1j + ws - 1) * span + (w2i - w2j + ws - 1))
            as usize
    }
}

/// Keys a block of the subgroup kernel's key rows: the largest divisor of the window side
/// `ws` that is at most the subgroup's `sg` lanes. The kernel unrolls a block's keys for every
/// query: with FAX's 32-wide windows unrolled whole, 4 queries a lane compiled in 10 s and 8
/// in 38, in blocks of 8 keys in 0.9 and 2.6, at the same speed (Zen 5 EPYC, Mesa 25).
fn key_block(ws: usize, sg: usize) -> usize {
    (1..=ws.min(sg))
        .rev()
        .find(|d| ws.is_multiple_of(*d))
        .unwrap_or(1)
}

/// Queries each lane of a subgroup kernel carries, sharing every key's loads and shuffles: 8 in
/// `attention_subgroup_texels_q8`, 4 in the others.
fn queries_per_lane(kernel: &Candidate) -> usize {
    if kernel.kernel == ShaderSource::ATTENTION_SUBGROUP_TEXELS_Q8.name {
        8
    } else {
        4
    }
}

crate::kernel_params! {
    struct Params {
        agents: u32,
        height: u32,
        width: u32,
        window: u32,
        heads: u32,
        channels: u32,
        grid_mode: u32,
        scale: f32,
        // The subgroup kernel's QPL again, as a run-time trip count (keeps loops rolled).
        queries_per_lane: u32,
        table_rows: u32,
        _pad: [u32; 2],
    }
}

/// The kernels that can run `shape`'s attention on `ctx`: a subgroup of queries sharing each
/// key's loads (where a head's vec4s fit the lanes), first reading qkv and the bias table from
/// texel copies with 8 queries a lane, then with 4, qkv's copy made each frame
/// (`gpu/texels.rs`: on lavapipe, Zen 5 EPYC, Mesa 25, the kernel compiled in 0.81-0.84 s
/// against 1.82-1.84 s and ran a 5-agent window layer in 27.1 against 30.1 ms,
/// `examples/compile_time`), then from the buffers; and a query per
/// invocation, first streaming key / value tiles through workgroup memory (GPUs), then reading
/// every key from global memory.
pub fn candidates(ctx: &GpuContext, shape: &AttentionShape) -> Vec<Candidate> {
    let mut list = Vec::new();
    if let Some(sg) = subgroup_size(ctx).filter(|&sg| shape.dim_head / 4 <= sg as usize) {
        let tokens = shape.agents * shape.height * shape.width;
        let fit = ctx.texels_fit(tokens * 3 * shape.channels() / 4)
            && ctx.texels_fit(shape.table_rows() * shape.heads);
        // 8 queries a lane first: at SwapFusion's window layer 14.5 against 19.9 ms, its grid
        // layer 14.9 against 17.2 (5 agents), FAX's self-attention (32-wide windows) 19.5
        // against 22.8 (Zen 5 EPYC, Mesa 25, `compile_time ab`), for a compile of 2.6-2.7 s
        // against 0.8-0.9.
        if fit {
            list.push(Candidate::subgroup(
                ShaderSource::ATTENTION_SUBGROUP_TEXELS_Q8.name,
                sg,
            ));
        }
        push_with_texel_twin(
            &mut list,
            Candidate::subgroup(ShaderSource::ATTENTION_SUBGROUP.name, sg),
            fit,
        );
    }
    // The portable family: key / value tiles through workgroup memory (the GPU tier, the rule
    // where subgroups are not the fast path), then every key from global memory.
    let dh4 = shape.dim_head / 4;
    if shape.dim_head.is_multiple_of(4) && dh4 > 0 && 256 % dh4 == 0 {
        list.push(Candidate::portable(ShaderSource::ATTENTION_TILED.name));
    }
    list.push(Candidate::portable(ShaderSource::ATTENTION.name));
    list
}

/// `out` [M, C] = attention over `qkv` [M, 3C] within each group; `mask` `[M]` is 0 for keys that
/// must not be attended; `table` is the relative-position bias [(2L-1)(2ws-1)^2, heads].
/// `key_slots` holds one u32, written per frame: keys live only in slots `0..key_slots[0]` (the
/// mask is zero beyond, as for padded slots), so the key loops stop there - exact, and on
/// lavapipe a masked key costs nearly what a live one does.
///
/// `key_rows`, where given: a grid written per frame ([`key_rows_grid`]) for the texel kernels'
/// copy of qkv, so that it refreshes only the rows of the slots with keys (their k and v: the
/// queries come from the buffer); without it the copy takes every row.
pub fn attention(
    ctx: &GpuContext,
    label: &str,
    shape: &AttentionShape,
    (qkv, mask, key_slots): (&Tensor, &Tensor, &Tensor),
    (table, key_rows): (&Tensor, Option<&wgpu::Buffer>),
    out: &Tensor,
) -> Result<Step> {
    let tokens = shape.agents * shape.height * shape.width;
    qkv.expect_len(label, "qkv", tokens * 3 * shape.channels())?;
    mask.expect_len(label, "mask", tokens)?;
    key_slots.expect(label, "key_slots", &[1])?;
    table.expect(label, "table", &[shape.table_rows(), shape.heads])?;
    out.expect_len(label, "out", tokens * shape.channels())?;
    let params = Params {
        agents: shape.agents as u32,
        height: shape.height as u32,
        width: shape.width as u32,
        window: shape.window as u32,
        heads: shape.heads as u32,
        channels: shape.channels() as u32,
        grid_mode: (shape.partition == Partition::Grid) as u32,
        scale: (shape.dim_head as f32).powf(-0.5),
        queries_per_lane: 0, // the kernel's (attention_step)
        table_rows: shape.table_rows() as u32,
        _pad: [0; 2],
    };
    // Timed with every key live (the frame writes the mask and the key slots; zero at load).
    let trial = std::cell::OnceCell::new();
    choose_measured(
        ctx,
        "attention",
        &format!("{shape:?}"),
        &candidates(ctx, shape),
        |kernel, timing| {
            let (mask, key_slots) = if timing {
                let (m, k) = trial.get_or_init(|| {
                    (
                        ctx.tensor_from(
                            "attention: every key live",
                            &[tokens],
                            &vec![1.0f32; tokens],
                        ),
                        ctx.tensor_from("attention: every slot", &[1], &[shape.agents as u32]),
                    )
                });
                (m, k)
            } else {
                (mask, key_slots)
            };
            // Trials refresh every row (the full grid), as a frame with every slot live.
            let key_rows = key_rows.filter(|_| !timing);
            attention_step(
                ctx,
                label,
                kernel,
                shape,
                &params,
                (qkv, mask, table),
                (out, key_slots, key_rows),
            )
        },
    )
    // Scores and weighted values, every query against its group's keys (all slots live).
    .map(|s| s.with_flops((4 * tokens * shape.tokens_per_group() * shape.channels()) as u64))
}

/// The step of one attention kernel (a candidate of [`candidates`]).
fn attention_step(
    ctx: &GpuContext,
    label: &str,
    kernel: Candidate,
    shape: &AttentionShape,
    params: &Params,
    (qkv, mask, table): (&Tensor, &Tensor, &Tensor),
    (out, key_slots, key_rows): (&Tensor, &Tensor, Option<&wgpu::Buffer>),
) -> Result<Step> {
    let dh4 = shape.dim_head / 4;
    let texels = kernel.reads_texels();
    // The texel copies: qkv's k and v refreshed by the step's prelude each frame (the frame
    // writes them; the rows of the slots with keys where a per-frame grid says which), the bias
    // table's (a weight) written once, now; the mask and the queries are read from buffers.
    let copies = if texels {
        let (copy, refresh) =
            window_texels_of(ctx, label, qkv, TexelFormat::Vec4, kv_window(shape))?;
        let refresh = match key_rows {
            Some(grid) => refresh.indirect(grid),
            None => refresh,
        };
        Some((
            (copy, refresh),
            static_texels(ctx, label, table, TexelFormat::Scalar)?,
        ))
    } else {
        None
    };
    let read: [Binding; 3] = match &copies {
        Some(((q, _), t)) => [q.into(), mask.buffer().into(), t.into()],
        None => [
            qkv.buffer().into(),
            mask.buffer().into(),
            table.buffer().into(),
        ],
    };
    let mut bindings = vec![
        ("qkv", read[0]),
        ("mask", read[1]),
        ("table", read[2]),
        ("out", out.buffer().into()),
        ("key_slots", key_slots.buffer().into()),
    ];
    if texels {
        bindings.push(("queries", qkv.buffer().into()));
    }
    if let Some(sg) = kernel.subgroup {
        // One subgroup of queries per workgroup, sharing every key's loads.
        let qpl = queries_per_lane(&kernel);
        let params = Params {
            queries_per_lane: qpl as u32,
            ..*params
        };
        let step = Step::build_bound(
            ctx,
            label,
            kernel.source(),
            &Defines::new()
                .set("TEXELS", texels)
                .set("DH4", dh4)
                .set("SG", sg)
                .set("QPL", qpl)
                .set("WS", shape.window)
                .set("KB", key_block(shape.window, sg as usize))
                // Lane i's query in column i of its window row, and each tile QPL whole
                // window rows of one agent (the kernel loads the bias once per key agent).
                .set(
                    "BIAS_SHUFFLE",
                    shape.window == sg as usize
                        && shape.window.is_multiple_of(qpl)
                        && shape.tokens_per_group().is_multiple_of(qpl * sg as usize),
                ),
            &params,
            &bindings,
            [
                shape.tokens_per_group().div_ceil(qpl * sg as usize) as u32,
                shape.heads as u32,
                shape.groups() as u32,
            ],
        )?;
        return Ok(match copies {
            Some(((_, q), _)) => step.after(vec![q]),
            None => step,
        });
    }
    // A query per invocation, 64 a workgroup (the tiled kernel's workgroup shares each tile of
    // keys).
    Step::build_bound(
        ctx,
        label,
        kernel.source(),
        &Defines::new().set("TEXELS", false).set("DH4", dh4),
        params,
        &bindings,
        [
            shape.tokens_per_group().div_ceil(64) as u32,
            shape.heads as u32,
            shape.groups() as u32,
        ],
    )
}

/// The part of qkv's rows the texel kernels read from the copy: k and v ([M, 3C] in vec4s).
fn kv_window(shape: &AttentionShape) -> Window {
    let c4 = shape.channels() / 4;
    Window {
        stride: 3 * c4,
        offset: c4,
        columns: 2 * c4,
    }
}

/// The grid of the copy's refresh over the rows of the first `slots` slots (see [`attention`]).
pub fn key_rows_grid(shape: &AttentionShape, slots: usize) -> [u32; 3] {
    window_grid(&kv_window(shape), slots * shape.height * shape.width)
}

/// CPU reference, literally as the official module: gather a group, form the full score matrix
/// `q k^T * scale + bias`, fill masked keys with -inf, softmax, multiply by v, scatter back.
pub fn attention_ref(shape: &AttentionShape, qkv: &[f32], mask: &[f32], table: &[f32]) -> Vec<f32> {
    let c = shape.channels();
    let dh = shape.dim_head;
    let n = shape.tokens_per_group();
    let scale = (dh as f32).powf(-0.5);
    let rows = shape.agents * shape.height * shape.width;
    let mut out = vec![0.0f32; rows * c];
    let mut sim = vec![0.0f32; n * n];
    for g in 0..shape.groups() {
        let tok: Vec<usize> = (0..n).map(|t| shape.token_row(g, t)).collect();
        for h in 0..shape.heads {
            for i in 0..n {
                let q = &qkv[tok[i] * 3 * c + h * dh..][..dh];
                for j in 0..n {
                    let k = &qkv[tok[j] * 3 * c + c + h * dh..][..dh];
                    let dot: f32 = q.iter().zip(k).map(|(a, b)| a * scale * b).sum();
                    let s = dot + table[shape.relative_index(i, j) * shape.heads + h];
                    sim[i * n + j] = if mask[tok[j]] == 0.0 {
                        f32::NEG_INFINITY
                    } else {
                        s
                    };
                }
                let row = &mut sim[i * n..(i + 1) * n];
                let max = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0f32;
                for s in row.iter_mut() {
                    *s = (*s - max).exp();
                    sum += *s;
                }
                let o = &mut out[tok[i] * c + h * dh..][..dh];
                for (j, &p) in row.iter().enumerate() {
                    let v = &qkv[tok[j] * 3 * c + 2 * c + h * dh..][..dh];
                    for d in 0..dh {
                        o[d] += p / sum * v[d];
                    }
                }
            }
        }
    }
    out
}
