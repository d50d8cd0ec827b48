//! The kernel cases: every kernel against its CPU reference on random inputs (small shapes,
//! odd sizes to reach the ragged edges), each a function of the context it runs on.
//! [`kernel_tests!`] makes one `#[test]` of each for a binary: `tests/kernels.rs` (the adapter's
//! best features) and `tests/kernels_fallback.rs` (f16 and subgroups switched off).

use super::{assert_close, assert_close_padded, rng, uniform, uniform_f16, upload, zeros};
use cobevmoe::gpu::Schedule;
use cobevmoe::ops::agent_mean::{agent_mean, agent_mean_ref};
use cobevmoe::ops::attention::{attention, attention_ref, AttentionShape, Partition};
use cobevmoe::ops::gemm::{gemm, gemm_ref, Activation, Epilogue, GemmWeight};
use cobevmoe::ops::layer_norm::{layer_norm, layer_norm_ref};
use cobevmoe::ops::transpose::{transpose, transpose_ref};

/// The context a case runs on: the binary's (`kernel_tests!` passes it).
pub type Ctx = std::sync::Arc<cobevmoe::GpuContext>;

fn run(ctx: &cobevmoe::GpuContext, step: cobevmoe::gpu::Step) {
    let mut s = Schedule::new();
    s.push(step);
    s.run(ctx).unwrap();
}

/// Run `step` after asking which kernels can compute the case on this context (`candidates`,
/// the op's list): the portable kernel always, last; `software`, the subgroup kernel the case
/// is shaped for (or the portable one, for a case no subgroup kernel takes), exactly where the
/// adapter can run subgroup kernels; and the step runs the one `kernels::choose` picks.
fn run_variant(
    ctx: &cobevmoe::GpuContext,
    step: cobevmoe::gpu::Step,
    candidates: &[cobevmoe::ops::kernels::Candidate],
    software: &str,
    portable: &str,
) {
    use cobevmoe::ops::kernels::{choose, subgroup_size};
    let names: Vec<&str> = candidates.iter().map(|c| c.kernel).collect();
    assert_eq!(names.last(), Some(&portable), "{}: {names:?}", step.label);
    // `software == portable`: a case shaped so that no subgroup kernel applies.
    let expected = software != portable && subgroup_size(ctx).is_some();
    assert_eq!(
        candidates.iter().any(|c| c.subgroup.is_some()),
        expected,
        "{}: {names:?} on an adapter with subgroup size {:?}",
        step.label,
        subgroup_size(ctx)
    );
    if expected {
        assert!(names.contains(&software), "{}: {names:?}", step.label);
    }
    assert_eq!(
        step.kernel,
        choose(ctx, candidates).kernel,
        "{}: the kernel chosen among {names:?}",
        step.label
    );
    let mut s = Schedule::new();
    s.push(step);
    s.run(ctx).unwrap();
}

pub fn layer_norm_matches_reference(ctx: &Ctx) {
    let mut r = rng(1);
    // 37 rows: a ragged last workgroup; 128 columns: several vec4s per lane where rows are
    // spread over a subgroup; 20: too narrow for that, the per-row kernel.
    for (rows, cols) in [(37, 32), (70, 128), (9, 20)] {
        let x: Vec<f32> = uniform(&mut r, rows * cols, 3.0)
            .iter()
            .map(|v| v + 1.5)
            .collect();
        let gamma = uniform(&mut r, cols, 1.0);
        let beta = uniform(&mut r, cols, 1.0);
        let (bx, bg, bb) = (
            upload(ctx, "x", &x),
            upload(ctx, "g", &gamma),
            upload(ctx, "b", &beta),
        );
        let by = zeros(ctx, "y", rows * cols);
        // Rows spread over a subgroup where a row is a whole number of vec4s per lane.
        let spread = cols.is_multiple_of(32);
        let software = if spread {
            "layer_norm_subgroup"
        } else {
            "layer_norm"
        };
        run_variant(
            ctx,
            layer_norm(
                ctx,
                "ln",
                &bx.view(&[rows, cols]).unwrap(),
                (&bg, &bb),
                &by,
                1e-5,
            )
            .unwrap(),
            &cobevmoe::ops::layer_norm::candidates(ctx, cols),
            software,
            "layer_norm",
        );
        let got = ctx.read_f32(by.buffer(), rows * cols).unwrap();
        assert_close(
            &format!("layer_norm {rows}x{cols}"),
            &got,
            &layer_norm_ref(&x, &gamma, &beta, cols, 1e-5),
            1e-4,
        );
    }
}

fn check_gemm(ctx: &Ctx, m: usize, k: usize, n: usize, epilogue: Epilogue, f16: bool, seed: u64) {
    gemm_case(ctx, m, k, n, epilogue, f16, seed, true);
}

/// Products against f16 weights with ragged edges for the packed GEMM (N a multiple of 8, not
/// of a workgroup's 8 x SG columns; M not a multiple of its 32 rows; K of 4 but not of 8).
pub const F16_GEMM_SHAPES: [(usize, usize, usize, u64); 3] =
    [(37, 20, 40, 15), (70, 64, 136, 16), (33, 128, 8, 17)];

/// One GEMM on random inputs against the CPU reference; `rule`: the step must run the kernel
/// the profile's rule picks (`run_variant`), else whatever the context builds (a forced
/// candidate). Returns the kernel that ran.
#[allow(clippy::too_many_arguments)]
pub fn gemm_case(
    ctx: &cobevmoe::GpuContext,
    m: usize,
    k: usize,
    n: usize,
    epilogue: Epilogue,
    f16: bool,
    seed: u64,
    rule: bool,
) -> &'static str {
    let mut r = rng(seed);
    let a = uniform(&mut r, m * k, 1.0);
    let mut w_t = uniform(&mut r, n * k, 1.0); // PyTorch layout (out = n, in = k)
    let bias = uniform(&mut r, n, 1.0);
    let c0 = uniform(&mut r, m * n, 1.0);
    let weight = if f16 {
        let bits: Vec<u16> = w_t
            .iter()
            .map(|&v| half::f16::from_f32(v).to_bits())
            .collect();
        // The reference sees exactly the values the GPU reads.
        w_t = bits
            .iter()
            .map(|&b| half::f16::from_bits(b).to_f32())
            .collect();
        GemmWeight::from_torch_f16(ctx, "w", &bits, n, k)
    } else {
        GemmWeight::from_torch_f32(ctx, "w", &w_t, n, k)
    };
    let (ba, bbias, bc) = (
        upload(ctx, "a", &a),
        upload(ctx, "bias", &bias),
        upload(ctx, "c", &c0),
    );
    // Few rows against f16 weights: the packed-half GEMV where subgroups are the fast path;
    // more rows against f16 weights, N a multiple of 8: the GEMM reading them packed.
    let packed = weight.f16 && n.is_multiple_of(8);
    // Each first with B from its texel copy (a weight is static).
    let software = match (packed, m <= 8 && (k / 4).is_multiple_of(8)) {
        (true, true) => "gemv_subgroup_texels",
        (true, false) => "gemm_subgroup_packed_texels",
        _ => "gemm_subgroup_texels",
    };
    let step = gemm(
        ctx,
        "gemm",
        &ba,
        &weight,
        epilogue.bias.then_some(&bbias),
        &bc,
        epilogue,
    )
    .unwrap();
    let kernel = step.kernel;
    if rule {
        let candidates = cobevmoe::ops::gemm::candidates(ctx, (m, k, n), (weight.f16, true), false);
        run_variant(ctx, step, &candidates, software, "gemm");
    } else {
        let mut s = Schedule::new();
        s.push(step);
        s.run(ctx).unwrap();
    }
    let got = ctx.read_f32(bc.buffer(), m * n).unwrap();
    let want = gemm_ref(
        &a,
        &w_t,
        epilogue.bias.then_some(&bias[..]),
        m,
        k,
        n,
        epilogue.activation,
        epilogue.accumulate.then_some(&c0[..]),
    );
    assert_close(
        &format!("gemm {m}x{k}x{n} {epilogue:?} f16={f16} ({kernel})"),
        &got,
        &want,
        1e-4,
    );
    kernel
}

pub fn gemm_plain_and_ragged_edges(ctx: &Ctx) {
    // Tiles of 32 rows (ragged at 150), of 16 for products of at most 128 rows (ragged at 37).
    check_gemm(ctx, 150, 20, 24, Epilogue::NONE, false, 11);
    check_gemm(ctx, 37, 20, 24, Epilogue::NONE, false, 2);
    check_gemm(ctx, 64, 128, 384, Epilogue::NONE, false, 3);
    check_gemm(ctx, 5, 8, 12, Epilogue::NONE, false, 4);
    // Products with few rows take tiles of 1 to 16 rows where subgroups are the fast path.
    check_gemm(ctx, 3, 16, 136, Epilogue::NONE, false, 7);
    check_gemm(ctx, 12, 24, 72, Epilogue::NONE, false, 8);
}

/// A batch of products in one dispatch (`gemm_batched`, Winograd's element-wise products):
/// each against the CPU reference of its own A and B, ragged row tiles, on the f32 subgroup GEMM
/// (the portable one where subgroups are not the fast path).
pub fn batched_gemm_matches_reference_for_each_product(ctx: &Ctx) {
    batched_gemm_cases(ctx, cobevmoe::ops::gemm::batched_kernel(ctx));
}

/// [`batched_gemm_matches_reference_for_each_product`]'s cases on `kernel`.
pub fn batched_gemm_cases(ctx: &cobevmoe::GpuContext, kernel: cobevmoe::ops::kernels::Candidate) {
    use cobevmoe::ops::gemm::gemm_batched;
    let mut r = rng(12);
    for (batch, m, k, n) in [
        (3, 150, 20, 24),
        (16, 37, 8, 36),
        (2, 5, 12, 8),
        (3, 70, 20, 72),
    ] {
        let a = uniform(&mut r, batch * m * k, 1.0);
        let b = uniform(&mut r, batch * k * n, 1.0); // [batch, K, N]
        let (ba, bc) = (
            upload(ctx, "a", &a),
            upload(ctx, "c", &vec![5.0f32; batch * m * n]),
        );
        let w = GemmWeight::batched(ctx, "b", &b, batch, k, n);
        let step = gemm_batched(ctx, "batched", (&ba, &w, &bc), batch, kernel).unwrap();
        assert_eq!(step.kernel, kernel.kernel);
        let mut s = Schedule::new();
        s.push(step);
        s.run(ctx).unwrap();
        let got = ctx.read_f32(bc.buffer(), batch * m * n).unwrap();
        for i in 0..batch {
            // gemm_ref takes PyTorch's (out, in) layout.
            let bt = cobevmoe::ops::gemm::transpose_host(&b[i * k * n..(i + 1) * k * n], k, n);
            let want = gemm_ref(
                &a[i * m * k..(i + 1) * m * k],
                &bt,
                None,
                m,
                k,
                n,
                Activation::None,
                None,
            );
            assert_close(
                &format!("product {i} of {batch} ({m}x{k}x{n}, {})", kernel.kernel),
                &got[i * m * n..(i + 1) * m * n],
                &want,
                1e-4,
            );
        }
    }
}

pub fn gemm_into_a_column_range_over_a_per_frame_number_of_rows(ctx: &Ctx) {
    // The k, v projection of SwapFusion: columns 8..24 of a 32-wide C, accumulate epilogue,
    // only the first `needed` of 80 rows (an indirect grid); everything else of C stays as it was.
    use cobevmoe::ops::gemm::{gemm_to_kernel, grid as gemm_grid, GemmOutput};
    let mut r = rng(9);
    let (m, k, n, stride, offset) = (80, 12, 16, 32, 8);
    let a = uniform(&mut r, m * k, 1.0);
    let w_t = uniform(&mut r, n * k, 1.0);
    let c0 = uniform(&mut r, m * stride, 1.0);
    let weight = GemmWeight::from_torch_f32(ctx, "w", &w_t, n, k);
    let (ba, bc) = (upload(ctx, "a", &a), upload(ctx, "c", &c0));
    let grid = ctx.indirect_args("grid");
    let residual = Epilogue {
        accumulate: true,
        accumulate_first: false,
        row_bias: false,
        ..Epilogue::NONE
    };
    let output = GemmOutput {
        columns: Some((stride, offset)),
        indirect: Some(&grid),
    };
    // The grid is the kernel's that the op built: asked of it, not recomputed.
    let mut s = cobevmoe::gpu::Schedule::new();
    let (step, kernel) =
        gemm_to_kernel(ctx, "gemm", &ba, (&weight, None), &bc, residual, output).unwrap();
    assert_eq!(step.kernel, kernel.kernel);
    s.push(step);
    for needed in [m, 37, 32] {
        ctx.queue
            .write_buffer(bc.buffer(), 0, bytemuck::cast_slice(&c0));
        let g = gemm_grid(&kernel, m, needed, n);
        ctx.queue.write_buffer(&grid, 0, bytemuck::cast_slice(&g));
        s.run(ctx).unwrap();
        let got = ctx.read_f32(bc.buffer(), m * stride).unwrap();
        let product = gemm_ref(&a, &w_t, None, m, k, n, Activation::None, None);
        // Rows past `needed` may be computed too (whole tiles of the kernel's rows), never
        // columns of another range.
        let tile = cobevmoe::ops::gemm::tile_rows(&kernel, m);
        let tile_end = needed.next_multiple_of(tile).min(m);
        for row in 0..m {
            for col in 0..stride {
                let before = c0[row * stride + col];
                let v = got[row * stride + col];
                let inside = (offset..offset + n).contains(&col);
                if inside && row < needed {
                    let want = before + product[row * n + col - offset];
                    assert!(
                        (v - want).abs() < 1e-4,
                        "row {row} col {col}: {v} vs {want}"
                    );
                } else if !inside || row >= tile_end {
                    assert_eq!(v, before, "row {row} col {col} must not change");
                }
            }
        }
    }
}

pub fn gemm_bias_gelu_and_residual_epilogues(ctx: &Ctx) {
    let bias_gelu = Epilogue {
        bias: true,
        activation: Activation::Gelu,
        accumulate: false,
        accumulate_first: false,
        row_bias: false,
    };
    let residual = Epilogue {
        bias: true,
        activation: Activation::None,
        accumulate: true,
        accumulate_first: false,
        row_bias: false,
    };
    check_gemm(ctx, 41, 32, 64, bias_gelu, false, 5);
    check_gemm(ctx, 41, 64, 32, residual, false, 6);
    check_gemm(
        ctx,
        33,
        16,
        8,
        Epilogue {
            accumulate: true,
            accumulate_first: false,
            row_bias: false,
            ..Epilogue::NONE
        },
        false,
        7,
    );
}

pub fn gemm_relu_and_sigmoid_epilogues_with_single_rows(ctx: &Ctx) {
    // The DMoE's small layers: one row (a pooled vector) or L rows.
    let relu = Epilogue {
        bias: true,
        activation: Activation::Relu,
        accumulate: false,
        accumulate_first: false,
        row_bias: false,
    };
    let sigmoid = Epilogue {
        bias: true,
        activation: Activation::Sigmoid,
        accumulate: false,
        accumulate_first: false,
        row_bias: false,
    };
    check_gemm(ctx, 1, 32, 8, relu, false, 12);
    check_gemm(ctx, 5, 128, 128, relu, false, 13);
    check_gemm(ctx, 1, 8, 32, sigmoid, false, 14);
}

pub fn gemm_with_f16_weights(ctx: &Ctx) {
    // Widened to f32 on adapters without SHADER_F16: the same test covers both paths.
    eprintln!("SHADER_F16: {}", ctx.has_f16());
    for (m, k, n, seed) in F16_GEMM_SHAPES {
        check_gemm(ctx, m, k, n, Epilogue::NONE, true, seed);
    }
    check_gemm(
        ctx,
        37,
        32,
        24,
        Epilogue {
            bias: true,
            activation: Activation::Gelu,
            accumulate: false,
            accumulate_first: false,
            row_bias: false,
        },
        true,
        8,
    );
    check_gemm(
        ctx,
        29,
        64,
        64,
        Epilogue {
            bias: true,
            activation: Activation::None,
            accumulate: true,
            accumulate_first: false,
            row_bias: false,
        },
        true,
        9,
    );
    // Few rows against f16 weights (the DMoE generator's shape, small): packed-half loads where
    // subgroups are fast; 1, 3 and 5 rows, a ragged last column tile (N = 136), bias.
    let bias = Epilogue {
        bias: true,
        ..Epilogue::NONE
    };
    check_gemm(ctx, 1, 64, 136, bias, true, 10);
    check_gemm(ctx, 3, 32, 40, bias, true, 11);
    check_gemm(ctx, 5, 96, 264, Epilogue::NONE, true, 12);
}

fn check_attention(ctx: &Ctx, partition: Partition, real: usize, seed: u64) {
    let shape = AttentionShape {
        agents: 5,
        height: 8,
        width: 8,
        window: 4,
        heads: 2,
        dim_head: 8,
        partition,
    };
    check_attention_shape(ctx, shape, real, seed);
}

fn check_attention_shape(ctx: &Ctx, shape: AttentionShape, real: usize, seed: u64) {
    attention_case(ctx, shape, real, seed, true);
}

/// One attention case held to the CPU reference; the kernel that ran. `rule`: the step must
/// run the kernel the profile's rule picks (a context with a forced kernel runs that one).
pub fn attention_case(
    ctx: &cobevmoe::GpuContext,
    shape: AttentionShape,
    real: usize,
    seed: u64,
    rule: bool,
) -> &'static str {
    let mut r = rng(seed);
    let partition = shape.partition;
    let rows = shape.agents * shape.height * shape.width;
    let c = shape.channels();
    let qkv = uniform(&mut r, rows * 3 * c, 2.0);
    let mask = super::agent_mask(&mut r, shape.agents, shape.height * shape.width, real);
    let table = uniform(&mut r, shape.table_rows() * shape.heads, 1.0);
    let (bq, bm, bt) = (
        upload(ctx, "qkv", &qkv),
        upload(ctx, "mask", &mask),
        upload(ctx, "table", &table),
    );
    let table_t = bt.view(&[shape.table_rows(), shape.heads]).unwrap();
    let bo = zeros(ctx, "out", rows * c);
    let all_slots = upload(ctx, "key_slots", &[shape.agents as u32]);
    let step = attention(
        ctx,
        "attention",
        &shape,
        (&bq, &bm, &all_slots),
        (&table_t, None),
        &bo,
    )
    .unwrap();
    let ran = step.kernel;
    if rule {
        run_variant(
            ctx,
            step,
            &cobevmoe::ops::attention::candidates(ctx, &shape),
            "attention_subgroup_texels",
            "attention",
        );
    } else {
        let mut s = Schedule::new();
        s.push(step);
        s.run(ctx).unwrap();
    }
    let got = ctx.read_f32(bo.buffer(), rows * c).unwrap();
    let want = attention_ref(&shape, &qkv, &mask, &table);
    // Stopping the key loops after the real slots (all of the rest is masked) changes nothing,
    // nor does refreshing the texel kernels' copy for those slots' rows alone (a per-frame
    // grid; qkv uploaded again, so that its copy is a new one: the other rows' queries must
    // come from the buffer).
    let real_slots = upload(ctx, "key_slots", &[real as u32]);
    let bq2 = upload(ctx, "qkv again", &qkv);
    let key_rows = ctx.indirect_args("key rows");
    let grid = cobevmoe::ops::attention::key_rows_grid(&shape, real);
    ctx.queue
        .write_buffer(&key_rows, 0, bytemuck::cast_slice(&grid));
    let bo2 = zeros(ctx, "out", rows * c);
    run(
        ctx,
        attention(
            ctx,
            "attention",
            &shape,
            (&bq2, &bm, &real_slots),
            (&table_t, Some(&key_rows)),
            &bo2,
        )
        .unwrap(),
    );
    assert_eq!(
        ctx.read_f32(bo2.buffer(), rows * c).unwrap(),
        got,
        "key_slots = {real}"
    );
    assert_close(
        &format!("attention {partition:?}, {real} real agents ({ran})"),
        &got,
        &want,
        1e-4,
    );
    ran
}

pub fn attention_with_windows_as_wide_as_a_subgroup(ctx: &Ctx) {
    // Window 8 (the OPV2V one) and 32 channels: on 8-lane subgroups this takes the kernel's
    // shuffled-bias path, and a 16 x 16 map gives more than one window per side.
    for (partition, real, seed) in [(Partition::Window, 2, 60), (Partition::Grid, 3, 61)] {
        let shape = AttentionShape {
            agents: 3,
            height: 16,
            width: 16,
            window: 8,
            heads: 2,
            dim_head: 16,
            partition,
        };
        check_attention_shape(ctx, shape, real, seed);
    }
}

pub fn window_attention_with_masked_keys_for_1_to_5_agents(ctx: &Ctx) {
    for real in 1..=5 {
        check_attention(ctx, Partition::Window, real, 10 + real as u64);
    }
}

pub fn grid_attention_with_masked_keys_for_1_to_5_agents(ctx: &Ctx) {
    for real in 1..=5 {
        check_attention(ctx, Partition::Grid, real, 20 + real as u64);
    }
}

pub fn masked_keys_change_nothing_when_their_values_change(ctx: &Ctx) {
    // The contract the skipping relies on: a masked key's k and v never reach the output.
    let mut r = rng(30);
    let shape = AttentionShape {
        agents: 3,
        height: 8,
        width: 8,
        window: 4,
        heads: 2,
        dim_head: 8,
        partition: Partition::Window,
    };
    let (rows, c) = (shape.agents * 64, shape.channels());
    let mut qkv = uniform(&mut r, rows * 3 * c, 2.0);
    let mask = super::agent_mask(&mut r, 3, 64, 2);
    let table = uniform(&mut r, shape.table_rows() * shape.heads, 1.0);
    let out_of = |qkv: &[f32]| {
        let (bq, bm, bt) = (
            upload(ctx, "qkv", qkv),
            upload(ctx, "mask", &mask),
            upload(ctx, "table", &table),
        );
        let bo = zeros(ctx, "out", rows * c);
        let slots = upload(ctx, "key_slots", &[shape.agents as u32]);
        run(
            ctx,
            attention(
                ctx,
                "attention",
                &shape,
                (&bq, &bm, &slots),
                (&bt.view(&[shape.table_rows(), shape.heads]).unwrap(), None),
                &bo,
            )
            .unwrap(),
        );
        ctx.read_f32(bo.buffer(), rows * c).unwrap()
    };
    let before = out_of(&qkv);
    for row in 0..rows {
        if mask[row] == 0.0 {
            for v in &mut qkv[row * 3 * c + c..(row + 1) * 3 * c] {
                *v = 1e3;
            }
        }
    }
    let after = out_of(&qkv);
    // Rows whose query is real keep their output exactly (padded rows' q did not change either).
    assert_eq!(before, after);
}

pub fn texel_copies_hold_every_element_in_every_format(ctx: &Ctx) {
    use cobevmoe::gpu::TexelFormat;
    use cobevmoe::ops::texels::{texel_ref, texels_of};
    let mut r = rng(41);
    // More than one row of 4096 texels, and a ragged last row; a one-texel copy.
    for (len, format) in [
        (4 * 5000, TexelFormat::Vec4),
        (9000, TexelFormat::Scalar),
        (4, TexelFormat::Vec4),
        (1, TexelFormat::Scalar),
        // f16 pairs as u32 words (here random f32 bits, copied bit for bit).
        (4 * 4099, TexelFormat::Vec4U32),
        (2 * 5001, TexelFormat::Vec2U32),
    ] {
        let x = uniform(&mut r, len, 2.0);
        let t = upload(ctx, "x", &x);
        let (texels, step) = texels_of(ctx, "copy", &t, format).unwrap();
        run(ctx, step);
        let got = ctx.read_texels(&texels).unwrap();
        let want: Vec<f32> = (0..texels.len())
            .flat_map(|i| texel_ref(&x, format, i))
            .collect();
        assert_eq!(got, want, "{len} elements, {format:?}");
    }
    // A tensor that does not fill the copy is refused by name.
    let t = upload(ctx, "odd", &[1.0, 2.0, 3.0]);
    let texels = ctx.texels("odd", 1, TexelFormat::Vec4).unwrap();
    let Err(e) = cobevmoe::ops::texels::copy_to_texels(ctx, "copy", &t, &texels) else {
        panic!("three values made a texel copy of one vec4");
    };
    assert!(e.to_string().contains("`odd`"), "{e}");
}

pub fn agent_mean_matches_reference(ctx: &Ctx) {
    let mut r = rng(40);
    let (slots, per) = (5, 36 * 8);
    let x = uniform(&mut r, slots * per, 2.0);
    let (bx, bo) = (upload(ctx, "x", &x), zeros(ctx, "o", per));
    run(ctx, agent_mean(ctx, "mean", &bx, &bo, slots).unwrap());
    assert_close(
        "agent_mean",
        &ctx.read_f32(bo.buffer(), per).unwrap(),
        &agent_mean_ref(&x, slots),
        1e-5,
    );
}

pub fn transpose_matches_reference(ctx: &Ctx) {
    let mut r = rng(41);
    // Small; rows past one workgroup and ragged; columns and rows past the 65535 workgroups
    // of one grid dimension (the kernel strides over both).
    // Multiples of 4 go by 4 x 4 tiles (columns past the grid limit in tiles too).
    for (b, rows, cols) in [
        (3, 12, 20),
        (2, 128, 36),
        (1, 8, 4 * 65_600),
        (2, 150, 7),
        (1, 3, 70_000),
        (1, 64 * 65535 + 70, 1),
    ] {
        let x = uniform(&mut r, b * rows * cols, 2.0);
        let (bx, bo) = (upload(ctx, "x", &x), zeros(ctx, "o", x.len()));
        let step = transpose(ctx, "t", &bx, &bo, (b, rows, cols)).unwrap();
        let tiles = rows % 4 == 0 && cols % 4 == 0;
        assert_eq!(
            step.kernel,
            if tiles {
                "transpose_tiles"
            } else {
                "transpose"
            },
            "{rows} x {cols}"
        );
        run(ctx, step);
        assert_eq!(
            ctx.read_f32(bo.buffer(), x.len()).unwrap(),
            transpose_ref(&x, b, rows, cols),
            "transpose {b} x {rows} x {cols}"
        );
    }
}

pub fn pipelines_are_cached(ctx: &Ctx) {
    let defines = cobevmoe::gpu::Defines::new()
        .set("DH4", 2)
        .set("TEXELS", false);
    let first = ctx
        .pipeline(&cobevmoe::gpu::ShaderSource::ATTENTION, &defines)
        .unwrap()
        .0;
    let again = ctx
        .pipeline(&cobevmoe::gpu::ShaderSource::ATTENTION, &defines)
        .unwrap()
        .0;
    assert!(
        std::sync::Arc::ptr_eq(&first, &again),
        "the same kernel was compiled twice"
    );
    let other = ctx
        .pipeline(
            &cobevmoe::gpu::ShaderSource::ATTENTION,
            &cobevmoe::gpu::Defines::new()
                .set("DH4", 4)
                .set("TEXELS", false),
        )
        .unwrap()
        .0;
    assert!(
        !std::sync::Arc::ptr_eq(&first, &other),
        "different defines must be different pipelines"
    );
}

pub fn an_unknown_adapter_is_a_clear_error(_ctx: &Ctx) {
    let err =
        cobevmoe::GpuContext::new(cobevmoe::AdapterChoice::Named("no-such-adapter-xyz".into()))
            .err()
            .expect("no adapter has that name")
            .to_string();
    assert!(
        err.contains("no GPU adapter found named like 'no-such-adapter-xyz'"),
        "{err}"
    );
    assert!(err.contains("Name one of the adapters listed"), "{err}");
    // Asking for a hardware GPU where only the software adapter exists points to it, rather
    // than to installing what is already there.
    if let Err(e) = cobevmoe::GpuContext::new(cobevmoe::AdapterChoice::Gpu) {
        let err = e.to_string();
        assert!(
            err.contains("--adapter software") && !err.contains("apt-get"),
            "{err}"
        );
    }
}

pub fn f16_weights_fall_back_to_f32_without_shader_f16(_ctx: &Ctx) {
    // A second device with SHADER_F16 switched off: f16 files are widened at load and the f32
    // GEMM runs them, to the same results.
    let ctx = cobevmoe::GpuContext::with_options(cobevmoe::gpu::ContextOptions {
        allow_f16: false,
        ..Default::default()
    })
    .unwrap();
    assert!(!ctx.has_f16());
    let mut r = rng(60);
    let (m, k, n) = (19, 16, 24);
    let a = uniform(&mut r, m * k, 1.0);
    let (bits, w_t) = uniform_f16(&mut r, n * k, 1.0);
    let weight = GemmWeight::from_torch_f16(&ctx, "w", &bits, n, k);
    assert!(!weight.f16);
    let (ba, bc) = (upload(&ctx, "a", &a), zeros(&ctx, "c", m * n));
    let mut s = Schedule::new();
    s.push(gemm(&ctx, "gemm", &ba, &weight, None, &bc, Epilogue::NONE).unwrap());
    s.run(&ctx).unwrap();
    let want = gemm_ref(&a, &w_t, None, m, k, n, Activation::None, None);
    assert_close(
        "gemm, f16 widened",
        &ctx.read_f32(bc.buffer(), m * n).unwrap(),
        &want,
        1e-4,
    );
}

fn random_transform(r: &mut rand::rngs::SmallRng) -> nalgebra::Matrix4<f64> {
    use rand::Rng;
    let yaw: f64 = r.random_range(-180.0..180.0);
    let pose = [
        r.random_range(-40.0..40.0),
        r.random_range(-40.0..40.0),
        0.0,
        0.0,
        yaw,
        0.0,
    ];
    cobevmoe::model::geometry::agent_to_ego(&[[0.0; 6], pose])[1]
}

pub fn warp_and_roi_mask_match_reference_on_random_transforms(ctx: &Ctx) {
    use cobevmoe::model::geometry::{feature_sampling, roi_sampling};
    use cobevmoe::ops::warp::{pack_maps, roi_mask, roi_mask_ref, warp, warp_ref};
    let mut r = rng(70);
    let (l, c, h, w) = (4, 8, 16, 12); // not square: the transposed frame must be handled
    let mut transforms = vec![nalgebra::Matrix4::identity()];
    transforms.extend((1..l).map(|_| random_transform(&mut r)));
    let fmaps: Vec<_> = transforms
        .iter()
        .map(|t| feature_sampling(t, h, w, 3.125))
        .collect();
    let rmaps: Vec<_> = transforms
        .iter()
        .map(|t| roi_sampling(t, h, w, 3.125))
        .collect();
    let cav = vec![1.0, 1.0, 0.0, 1.0];
    let src = uniform(&mut r, l * c * h * w, 1.0);
    let (bs, bf, br, bc) = (
        upload(ctx, "src", &src),
        upload(ctx, "fmaps", &pack_maps(&fmaps)),
        upload(ctx, "rmaps", &pack_maps(&rmaps)),
        upload(ctx, "cav", &cav),
    );
    let (bd, bt, bm) = (
        zeros(ctx, "dst", src.len()),
        zeros(ctx, "tokens", src.len()),
        zeros(ctx, "mask", l * h * w),
    );
    let all = upload(ctx, "used", &[l as u32]);
    let mut s = Schedule::new();
    s.push(warp(ctx, "warp", (l, c, h, w), (&bs, &bf, &all), &bd, &bt).unwrap());
    s.push(roi_mask(ctx, "roi", (l, h, w), (&br, &bc), &bm).unwrap());
    s.run(ctx).unwrap();
    let want = warp_ref(&src, &fmaps, c, h, w);
    let first = ctx.read_f32(bd.buffer(), src.len()).unwrap();
    assert_close("warp", &first, &want, 1e-4);
    // The token-major copy holds the same values, [L, H, W, C].
    let tokens = ctx.read_f32(bt.buffer(), src.len()).unwrap();
    let (area, maps) = (h * w, l);
    let want_tokens: Vec<f32> = (0..maps * area * c)
        .map(|i| {
            let (token, ch) = (i / c, i % c);
            want[((token / area) * c + ch) * area + token % area]
        })
        .collect();
    assert_close("warp tokens", &tokens, &want_tokens, 1e-4);
    // Slots from `used` on are zero in both layouts, whatever their input.
    let two = upload(ctx, "used", &[2u32]);
    let mut s = Schedule::new();
    s.push(warp(ctx, "warp", (l, c, h, w), (&bs, &bf, &two), &bd, &bt).unwrap());
    s.run(ctx).unwrap();
    let (got, tokens) = (
        ctx.read_f32(bd.buffer(), src.len()).unwrap(),
        ctx.read_f32(bt.buffer(), src.len()).unwrap(),
    );
    assert_eq!(got[..2 * c * area], first[..2 * c * area]);
    assert!(got[2 * c * area..]
        .iter()
        .chain(&tokens[2 * c * area..])
        .all(|&v| v == 0.0));
    let mask = ctx.read_f32(bm.buffer(), l * h * w).unwrap();
    assert_eq!(mask, roi_mask_ref(&rmaps, &cav, h, w), "ROI mask");
    assert!(
        mask[..h * w].iter().all(|&m| m == 1.0),
        "the ego's mask is all ones"
    );
    assert!(
        mask[2 * h * w..3 * h * w].iter().all(|&m| m == 0.0),
        "a padded slot's mask is zero"
    );
}

pub fn decoder_conv_with_bias_relu_upsample_and_padded_outputs(ctx: &Ctx) {
    use cobevmoe::ops::conv::{
        conv3x3, conv3x3_ref, conv_weights_for_kernel, ConvFlags, ConvShape,
    };
    let mut r = rng(90);
    // Where subgroups are fast: maps of at most 64 channels and upsampled maps, on grids 4k cells
    // wide, take the row-strip kernel, other maps with 4k input channels the implicit GEMM (36
    // out on a 6-wide grid: one vec4 column per lane over two tiles; 72: two columns per lane, a
    // ragged tile), the rest (6 in on a 6- or 11-wide grid) the direct kernel, which every
    // adapter has; the last column of the cases says which, and each case checks it ran. 5 out
    // is padded to 8, like the segmentation heads.
    // Upsampled inputs run as four 2x2 sub-pixel convs, checked here against the plain 3x3 conv
    // of the upsampled map; 18 x 22 gives each parity several pixel tiles, the last one ragged.
    // The last column: the kernel the case is for where subgroups are the fast path (the
    // portable profile runs conv3x3 for every case).
    const DIRECT: &str = "conv3x3";
    // (each reading its weights from a texel copy: `tests/tuning.rs` forces the buffer twins)
    const GEMM: &str = "conv3x3_subgroup_texels";
    const ROWS: &str = "conv3x3_rows_texels";
    for (ci, co, upsample, h, w, variant) in [
        (6, 5, false, 10, 12, ROWS),
        (6, 5, true, 10, 12, DIRECT),
        (8, 5, false, 10, 12, ROWS),
        (8, 5, true, 10, 12, GEMM),
        (8, 36, true, 10, 12, GEMM),
        (12, 72, true, 10, 12, GEMM),
        (8, 72, false, 10, 12, GEMM),
        (8, 8, true, 18, 22, GEMM),
        (6, 12, true, 18, 22, DIRECT),
        // Grids 4k cells wide and at most 64 channels: the row-strip kernel where subgroups are
        // fast (36 and 40 out: a ragged last block of output channels).
        (6, 12, true, 12, 16, ROWS),
        (8, 36, false, 6, 20, ROWS),
        (4, 8, true, 8, 8, ROWS),
        (8, 40, true, 10, 24, ROWS),
        // Grids 8k wide: two vec4s of a row per lane where not upsampled (one where it is).
        (8, 20, true, 6, 32, ROWS),
        (12, 8, false, 5, 16, ROWS),
        (6, 5, false, 7, 24, ROWS),
        // Rows of strips a multiple of the subgroup (8 on lavapipe, 32 at 256 wide): the
        // strips' neighbouring vec4s come from the lanes beside them; 128 wide, two
        // workgroups a row.
        (8, 12, false, 5, 128, ROWS),
        (72, 12, false, 3, 64, ROWS),
        (6, 8, true, 6, 64, ROWS),
        (4, 8, false, 3, 256, ROWS),
        // Multiples of 32 out: 32 channels (16 upsampled) and one vec4 a lane, with and without
        // the lanes' shared edges.
        (8, 32, false, 6, 16, ROWS),
        (6, 64, true, 8, 16, ROWS),
        (4, 32, false, 4, 128, ROWS),
        (5, 32, true, 4, 64, ROWS),
    ] {
        let (ih, iw) = if upsample { (h / 2, w / 2) } else { (h, w) };
        let x = uniform(&mut r, ci * ih * iw, 1.0);
        let torch_w = uniform(&mut r, co * ci * 9, 0.4);
        let bias = uniform(&mut r, co, 0.5);
        let (kw, kb) = conv_weights_for_kernel(&torch_w, &bias, ci, co, upsample);
        let padded = kb.len();
        let flags = ConvFlags {
            bias: true,
            relu: true,
            upsample,
            ..Default::default()
        };
        let shape = ConvShape {
            sets: 1,
            in_channels: ci,
            out_channels: padded,
            height: h,
            width: w,
        };
        let (bx, bw, bb, one) = (
            upload(ctx, "x", &x),
            upload(ctx, "w", &kw),
            upload(ctx, "b", &kb),
            upload(ctx, "one", &[1.0f32]),
        );
        let bo = zeros(ctx, "o", padded * h * w);
        run_variant(
            ctx,
            conv3x3(
                ctx,
                "conv",
                shape,
                flags,
                &bx,
                (&bw, &one, flags.bias.then_some(&bb)),
                &bo,
            )
            .unwrap(),
            &cobevmoe::ops::conv::candidates(ctx, &shape, flags),
            variant,
            DIRECT,
        );
        let got = ctx.read_f32(bo.buffer(), padded * h * w).unwrap();
        let want = conv3x3_ref(&x, &torch_w, Some(&bias), &[1.0], ci, co, h, w, flags);
        assert_close_padded(&format!("conv upsample={upsample}"), &got, &want, 1e-4);
    }
}

// The CoMoE cases by their plain names, for kernel_tests!.
#[allow(unused_imports)]
pub use comoe_kernels::*;

pub mod comoe_kernels {
    use super::*;
    use cobevmoe::ops::comoe::*;

    pub fn spatial_mean_matches_reference_at_an_offset(ctx: &Ctx) {
        let mut r = rng(80);
        let (rows, area, offset) = (70, 36, 5);
        let x = uniform(&mut r, rows * area, 2.0);
        let (bx, bo) = (
            upload(ctx, "x", &x),
            upload(ctx, "o", &vec![7.0f32; rows + offset]),
        );
        run(
            ctx,
            spatial_mean(ctx, "mean", (&bx, area), &bo, offset).unwrap(),
        );
        let got = ctx.read_f32(bo.buffer(), rows + offset).unwrap();
        assert!(
            got[..offset].iter().all(|&v| v == 7.0),
            "before the offset: untouched"
        );
        assert_close(
            "spatial_mean",
            &got[offset..],
            &spatial_mean_ref(&x, area),
            1e-5,
        );
    }

    pub fn both_poolings_match_reference_and_skip_padded_slots(ctx: &Ctx) {
        let mut r = rng(85);
        // The published dynamic pool ([128, 32, 32] by 8, stride 8) at a small size, a ragged
        // one (stride below the kernel, sizes that leave cells over), and adaptive pools whose
        // bins overlap (10 -> 4, 7 -> 3) or are single cells.
        let (l, c, h, w) = (3, 16, 10, 7);
        let cases = [
            Pooling::Dynamic {
                kernel: 4,
                stride: 4,
            },
            Pooling::Dynamic {
                kernel: 3,
                stride: 2,
            },
            Pooling::Static { size: 4 },
            Pooling::Static { size: 3 },
            Pooling::Static { size: 1 },
        ];
        let mut x = uniform(&mut r, l * c * h * w, 1.5);
        x[2 * c * h * w..].iter_mut().for_each(|v| *v = 0.0); // slot 2 padded: a zero map
        let cav = [1.0f32, 1.0, 0.0];
        let (bx, bc) = (upload(ctx, "x", &x), upload(ctx, "cav", &cav));
        for pooling in cases {
            let out: usize = pooling.output(c, h, w).unwrap().iter().product();
            let bz = upload(ctx, "z", &vec![9.0f32; l * out]);
            run(
                ctx,
                pool(ctx, "pool", pooling, (&bx, [l, c, h, w]), &bc, &bz).unwrap(),
            );
            let got = ctx.read_f32(bz.buffer(), l * out).unwrap();
            assert_close(
                &format!("{pooling:?}"),
                &got,
                &pool_ref(pooling, &x, [c, h, w]),
                1e-5,
            );
            assert!(
                got[2 * out..].iter().all(|&v| v == 0.0),
                "padded slot: z = 0"
            );
        }
        assert_eq!(
            Pooling::Dynamic {
                kernel: 8,
                stride: 8
            }
            .output(128, 32, 32),
            Some([16, 4, 4]),
            "the published pool gives mlp_input_dim 256"
        );
        assert_eq!(
            Pooling::Static { size: 8 }.output(128, 32, 32),
            Some([128, 8, 8])
        );
    }

    pub fn per_slot_linear_layers_match_reference_in_one_dispatch(ctx: &Ctx) {
        let mut r = rng(86);
        for (l, out, inp, relu) in [(5, 13, 7, false), (3, 64, 16, true), (2, 4, 8, true)] {
            let x = uniform(&mut r, l * inp, 1.0);
            let w = uniform(&mut r, l * out * inp, 0.5);
            let b = uniform(&mut r, l * out, 0.5);
            let bufs = [&x[..], &w, &b].map(|v| upload(ctx, "in", v));
            let bo = zeros(ctx, "o", l * out);
            run(
                ctx,
                slot_linear(
                    ctx,
                    "fc",
                    &bufs[0],
                    (&bufs[1], &bufs[2]),
                    &bo,
                    [l, out, inp],
                    relu,
                )
                .unwrap(),
            );
            assert_close(
                &format!("slot_linear {l}x{out}x{inp} relu={relu}"),
                &ctx.read_f32(bo.buffer(), l * out).unwrap(),
                &slot_linear_ref(&x, &w, &b, [out, inp], relu),
                1e-5,
            );
        }
    }

    pub fn masked_gate_matches_reference_for_1_to_5_real_agents_and_any_fill(ctx: &Ctx) {
        let mut r = rng(81);
        let (l, c) = (5, 24);
        for fill in [-1e9f32, -2.0, 0.0] {
            for real in 1..=5 {
                let pooled = uniform(&mut r, c, 2.0);
                let w = uniform(&mut r, l * c, 1.0);
                let b = uniform(&mut r, l, 1.0);
                let cav: Vec<f32> = (0..l).map(|k| (k < real) as u32 as f32).collect();
                let bufs = [&pooled[..], &w, &b, &cav].map(|v| upload(ctx, "in", v));
                let out = zeros(ctx, "gate", l);
                run(
                    ctx,
                    gate(
                        ctx,
                        "gate",
                        &bufs[0],
                        (&bufs[1], &bufs[2]),
                        &bufs[3],
                        &out,
                        fill,
                    )
                    .unwrap(),
                );
                let got = ctx.read_f32(out.buffer(), l).unwrap();
                assert_close(
                    &format!("gate, {real} real, fill {fill}"),
                    &got,
                    &gate_ref(&pooled, &w, &b, &cav, fill),
                    1e-6,
                );
                assert!((got.iter().sum::<f32>() - 1.0).abs() < 1e-6);
                if fill == -1e9 {
                    assert!(
                        got[real..].iter().all(|&a| a == 0.0),
                        "with the published fill, padded slots get exactly zero weight"
                    );
                    if real == 1 {
                        assert_eq!(got[0], 1.0, "a lone ego gets weight one");
                    }
                } else if real < l {
                    assert!(
                        got[real..].iter().all(|&a| a > 0.0),
                        "fill {fill}: weight > 0"
                    );
                }
            }
        }
    }

    pub fn gated_sum_matches_reference_with_scale_and_residual(ctx: &Ctx) {
        let mut r = rng(82);
        let (k, n) = (5, 64);
        let gate = vec![0.3, 0.0, 0.5, 0.2, 0.0];
        let x = uniform(&mut r, k * n, 1.0);
        let base = uniform(&mut r, n, 1.0);
        let (bg, bx, bb) = (
            upload(ctx, "g", &gate),
            upload(ctx, "x", &x),
            upload(ctx, "b", &base),
        );
        for (residual, scale) in [(false, 1.0), (true, 1.0), (true, 0.75), (false, 0.5)] {
            let bo = zeros(ctx, "o", n);
            run(
                ctx,
                gated_sum(ctx, "sum", (&bg, &bx), residual.then_some(&bb), &bo, scale).unwrap(),
            );
            let want = gated_sum_ref(&gate, &x, residual.then_some(&base[..]), scale);
            assert_close(
                &format!("gated_sum residual={residual} scale={scale}"),
                &ctx.read_f32(bo.buffer(), n).unwrap(),
                &want,
                1e-6,
            );
        }
    }

    pub fn fusion_weights_scale_each_map_block_and_keep_only_used_slots(ctx: &Ctx) {
        let mut r = rng(87);
        let (out, l, c) = (6, 4, 8);
        let w = uniform(&mut r, out * (l + 1) * c, 1.0);
        let v = uniform(&mut r, l + 1, 1.0);
        let (bw, bv) = (upload(ctx, "w", &w), upload(ctx, "v", &v));
        for used in 1..=l {
            let bu = upload(ctx, "used", &[used as u32]);
            let (ba, bf) = (zeros(ctx, "a", out * l * c), zeros(ctx, "f", out * c));
            run(
                ctx,
                fusion_weights(ctx, "fw", [out, l, c], (&bw, &bv, &bu), &ba, &bf).unwrap(),
            );
            let (want_a, want_f) = fusion_weights_ref(&w, &v, used, l, c);
            assert_close(
                &format!("slot weights, {used} used"),
                &ctx.read_f32(ba.buffer(), out * used * c).unwrap(),
                &want_a,
                0.0,
            );
            assert_close(
                "F_res weights",
                &ctx.read_f32(bf.buffer(), out * c).unwrap(),
                &want_f,
                0.0,
            );
        }
    }

    pub fn one_by_one_conv_as_a_gemm_over_maps_with_a_partial_product_first(ctx: &Ctx) {
        use cobevmoe::ops::gemm::{gemm, gemm_ref, Activation, Epilogue, GemmWeight};
        let mut r = rng(88);
        // fused = ReLU(A_x X + A_f F + b): X the first 2 of 3 stacked maps, F another buffer.
        // 10 output channels: a ragged last tile of rows, a bias padded to 12.
        let (out, c, area) = (10, 8, 36);
        let maps = uniform(&mut r, 3 * c * area, 1.0);
        let f = uniform(&mut r, c * area, 1.0);
        let (ax, af) = (
            uniform(&mut r, out * 2 * c, 0.5),
            uniform(&mut r, out * c, 0.5),
        );
        let b = uniform(&mut r, 12, 0.5);
        let bufs = [&maps[..], &f, &ax, &af, &b].map(|v| upload(ctx, "in", v));
        let bo = zeros(ctx, "o", out * area);
        let none = Epilogue::NONE;
        let finish = Epilogue {
            bias: true,
            activation: Activation::Relu,
            accumulate_first: true,
            row_bias: true,
            ..Epilogue::NONE
        };
        let x_part = GemmWeight::maps(bufs[0].buffer(), 2 * c, area);
        let f_part = GemmWeight::maps(bufs[1].buffer(), c, area);
        run(
            ctx,
            gemm(ctx, "x", &bufs[2], &x_part, None, &bo, none).unwrap(),
        );
        run(
            ctx,
            gemm(ctx, "f", &bufs[3], &f_part, Some(&bufs[4]), &bo, finish).unwrap(),
        );
        // gemm_ref takes B in PyTorch's (n, k) layout: the maps transposed.
        let t = |m: &[f32], k: usize| cobevmoe::ops::gemm::transpose_host(m, k, area);
        let px = gemm_ref(
            &ax,
            &t(&maps[..2 * c * area], 2 * c),
            None,
            out,
            2 * c,
            area,
            Activation::None,
            None,
        );
        let pf = gemm_ref(&af, &t(&f, c), None, out, c, area, Activation::None, None);
        let want: Vec<f32> = (0..out * area)
            .map(|i| (px[i] + pf[i] + b[i / area]).max(0.0))
            .collect();
        assert_close(
            "1x1 conv over two map buffers",
            &ctx.read_f32(bo.buffer(), out * area).unwrap(),
            &want,
            1e-4,
        );
    }

    pub fn dynamic_conv_matches_reference_for_every_expert_and_padding_mode(ctx: &Ctx) {
        use cobevmoe::ops::conv::{
            conv3x3, conv3x3_ref, kernel_layout, ConvFlags, ConvShape, PaddingMode,
        };
        let mut r = rng(83);
        // 8 channels: the implicit GEMM where subgroups are fast (the row-strip kernel takes
        // zero padding only); 6: the direct kernel everywhere.
        for (k, c, h, w) in [(3, 8, 7, 9), (2, 12, 5, 8), (3, 32, 16, 16)] {
            let x = uniform(&mut r, c * h * w, 1.0);
            let torch_w = uniform(&mut r, k * c * c * 9, 0.3); // [K, out, in, 3, 3]
            let index = kernel_layout(c, c, c);
            let permuted: Vec<f32> = (0..k)
                .flat_map(|e| {
                    index
                        .iter()
                        .map(|i| torch_w[e * c * c * 9 + i.unwrap()])
                        .collect::<Vec<_>>()
                })
                .collect();
            let mut enabled = vec![1.0; k];
            enabled[1] = 0.0;
            let (bx, bw, be) = (
                upload(ctx, "x", &x),
                upload(ctx, "w", &permuted),
                upload(ctx, "e", &enabled),
            );
            let shape = ConvShape {
                sets: k,
                in_channels: c,
                out_channels: c,
                height: h,
                width: w,
            };
            for padding in [
                PaddingMode::Zeros,
                PaddingMode::Reflect,
                PaddingMode::Replicate,
                PaddingMode::Circular,
            ] {
                for residual in [false, true] {
                    // Weights a frame writes, as CoMoE's generated kernels are.
                    let flags = ConvFlags {
                        residual,
                        padding,
                        per_frame_weights: true,
                        ..Default::default()
                    };
                    let bo = zeros(ctx, "o", k * c * h * w);
                    run(
                        ctx,
                        conv3x3(ctx, "conv", shape, flags, &bx, (&bw, &be, None), &bo).unwrap(),
                    );
                    let got = ctx.read_f32(bo.buffer(), k * c * h * w).unwrap();
                    let want = conv3x3_ref(&x, &torch_w, None, &enabled, c, c, h, w, flags);
                    assert_close(
                        &format!("dynamic conv {c}ch {padding:?} residual={residual}"),
                        &got,
                        &want,
                        1e-4,
                    );
                }
            }
        }
    }

    pub fn padding_modes_read_where_torch_pad_does(_ctx: &Ctx) {
        use cobevmoe::ops::conv::PaddingMode::*;
        // Axis of 5: index -1 and 5 are the cells just outside.
        assert_eq!(
            (Reflect.index(-1, 5), Reflect.index(5, 5)),
            (Some(1), Some(3))
        );
        assert_eq!(
            (Replicate.index(-1, 5), Replicate.index(5, 5)),
            (Some(0), Some(4))
        );
        assert_eq!(
            (Circular.index(-1, 5), Circular.index(5, 5)),
            (Some(4), Some(0))
        );
        assert_eq!((Zeros.index(-1, 5), Zeros.index(2, 5)), (None, Some(2)));
    }
}

pub fn segmentation_softmax_and_argmax_match_reference(ctx: &Ctx) {
    use cobevmoe::ops::segmentation::{segmentation, segmentation_ref};
    let mut r = rng(95);
    let (channels, area) = (8, 64);
    let mut logits = uniform(&mut r, channels * area, 4.0);
    logits[2 * area + 5] = logits[3 * area + 5]; // a tie between classes 0 and 1 of the head at 2
    logits[4 * area + 5] = logits[3 * area + 5] - 1.0;
    let bl = upload(ctx, "logits", &logits);
    for (classes, start) in [(2, 0), (3, 2)] {
        let (bp, bm) = (zeros(ctx, "prob", classes * area), zeros(ctx, "map", area));
        run(
            ctx,
            segmentation(ctx, "seg", &bl, (start, classes), &bp, &bm).unwrap(),
        );
        let (want_p, want_m) = segmentation_ref(&logits, classes, start, area);
        assert_close(
            "softmax",
            &ctx.read_f32(bp.buffer(), classes * area).unwrap(),
            &want_p,
            1e-6,
        );
        let words = ctx.read_f32(bm.buffer(), area).unwrap();
        let map: Vec<u8> = words.iter().map(|w| w.to_bits() as u8).collect();
        assert_eq!(map, want_m, "argmax, classes {start}..{}", start + classes);
    }
}

pub fn a_read_plan_returns_each_buffer_by_its_handle(ctx: &Ctx) {
    use cobevmoe::gpu::ReadPlan;
    let (a, b, c) = (
        upload(ctx, "a", &[1.0f32, 2.0]),
        upload(ctx, "b", &[3.0f32]),
        upload(ctx, "c", &[4.0f32, 5.0, 6.0]),
    );
    let mut plan = ReadPlan::new();
    let hc = plan.add(c.buffer());
    let skipped = plan.add_if(false, b.buffer());
    let ha = plan.add(a.buffer());
    assert!(skipped.is_none());
    let staging = ctx.staging("staging", plan.bytes());
    let encoder = ctx.device.create_command_encoder(&Default::default());
    let back = plan.submit(ctx, "read plan", encoder, &staging).unwrap();
    assert_eq!(back.f32(ha), vec![1.0, 2.0]);
    assert_eq!(back.f32(hc), vec![4.0, 5.0, 6.0]);
}

pub fn steps_are_checked_against_their_shaders_parameters_and_bindings(ctx: &Ctx) {
    use cobevmoe::gpu::{Defines, ShaderSource, Step};
    let (x, out) = (ctx.storage("x", 16), ctx.storage("out", 16));
    cobevmoe::kernel_params! {
        struct TransposeParams { batch: u32, rows: u32, cols: u32, _pad: u32 }
    }
    cobevmoe::kernel_params! {
        struct Misnamed { batch: u32, cols: u32, rows: u32, _pad: u32 }
    }
    let good = TransposeParams {
        batch: 1,
        rows: 2,
        cols: 2,
        _pad: 0,
    };
    let src = &ShaderSource::TRANSPOSE;
    let step = |bindings: &[(&str, &wgpu::Buffer)]| {
        Step::build(ctx, "t", src, &Defines::new(), &good, bindings, [1, 1, 1])
    };
    assert!(step(&[("x", &x), ("out", &out)]).is_ok());
    let err = step(&[("out", &out), ("x", &x)]).err().unwrap().to_string();
    assert!(err.contains("bindings"), "{err}");
    let bad = Misnamed {
        batch: 1,
        cols: 2,
        rows: 2,
        _pad: 0,
    };
    let err = Step::build(
        ctx,
        "t",
        src,
        &Defines::new(),
        &bad,
        &[("x", &x), ("out", &out)],
        [1, 1, 1],
    )
    .err()
    .unwrap()
    .to_string();
    assert!(err.contains("parameters"), "{err}");
}

/// One `#[test]` per kernel case, each on the context `$ctx()` gives: `tests/kernels.rs` runs
/// them on the adapter's default profile, `tests/kernels_fallback.rs` on the portable one.
#[macro_export]
macro_rules! kernel_tests {
    ($ctx:path) => {
        $crate::kernel_tests!(@each $ctx; layer_norm_matches_reference, gemm_plain_and_ragged_edges, batched_gemm_matches_reference_for_each_product, gemm_into_a_column_range_over_a_per_frame_number_of_rows, gemm_bias_gelu_and_residual_epilogues, gemm_relu_and_sigmoid_epilogues_with_single_rows, gemm_with_f16_weights, attention_with_windows_as_wide_as_a_subgroup, window_attention_with_masked_keys_for_1_to_5_agents, grid_attention_with_masked_keys_for_1_to_5_agents, masked_keys_change_nothing_when_their_values_change, texel_copies_hold_every_element_in_every_format, agent_mean_matches_reference, transpose_matches_reference, pipelines_are_cached, an_unknown_adapter_is_a_clear_error, f16_weights_fall_back_to_f32_without_shader_f16, warp_and_roi_mask_match_reference_on_random_transforms, decoder_conv_with_bias_relu_upsample_and_padded_outputs, spatial_mean_matches_reference_at_an_offset, both_poolings_match_reference_and_skip_padded_slots, per_slot_linear_layers_match_reference_in_one_dispatch, masked_gate_matches_reference_for_1_to_5_real_agents_and_any_fill, gated_sum_matches_reference_with_scale_and_residual, fusion_weights_scale_each_map_block_and_keep_only_used_slots, one_by_one_conv_as_a_gemm_over_maps_with_a_partial_product_first, dynamic_conv_matches_reference_for_every_expert_and_padding_mode, padding_modes_read_where_torch_pad_does, segmentation_softmax_and_argmax_match_reference, a_read_plan_returns_each_buffer_by_its_handle, steps_are_checked_against_their_shaders_parameters_and_bindings, conv2d_any_kernel_stride_and_padding_with_bias_relu_and_residual, max_pool_matches_reference_at_the_edges, image_prep_normalises_and_resizes_as_the_reference, bn_relu_and_pixel_unshuffle_match_reference, camera_embeddings_match_reference_in_both_layouts, bev_query_projections_match_layer_norm_then_linear, cross_view_attention_matches_reference_for_windows_and_grids, ops_refuse_tensors_of_the_wrong_size_by_name, pillar_features_and_scatter_match_reference, pixel_shuffle_into_a_channel_range_matches_reference);
    };
    (@each $ctx:path; $($case:ident),*) => {
        $(
            #[test]
            fn $case() {
                common::kernel_cases::$case(&$ctx());
            }
        )*
    };
}

/// A conv case's flags: bias and ReLU always, the residual, the maps' layouts (in, out), and
/// f32 weights or f16 ones packed with a kept BatchNorm scale.
pub fn conv_case_flags(
    add: bool,
    (in_blocked, out_blocked): (bool, bool),
    packed: bool,
) -> cobevmoe::ops::conv2d::Conv2dFlags {
    cobevmoe::ops::conv2d::Conv2dFlags {
        bias: true,
        relu: true,
        add,
        in_blocked,
        out_blocked,
        packed,
        scale: packed,
    }
}

/// A conv2d problem on random data (the input, the weights, a bias and what the output buffer
/// held before, for `add`), uploaded in the layouts `flags` names: the step `conv2d` builds for
/// it on a context, and that step's output against the CPU reference once it has run.
pub struct Conv2dCase {
    pub shape: cobevmoe::ops::conv2d::Conv2dShape,
    pub flags: cobevmoe::ops::conv2d::Conv2dFlags,
    x: Vec<f32>,
    torch_w: Vec<f32>,
    bias: Vec<f32>,
    prior: Vec<f32>,
    tensors: [cobevmoe::gpu::Tensor; 4], // x, weights, bias, out
}

impl Conv2dCase {
    pub fn new(
        ctx: &cobevmoe::GpuContext,
        r: &mut rand::rngs::SmallRng,
        shape: cobevmoe::ops::conv2d::Conv2dShape,
        flags: cobevmoe::ops::conv2d::Conv2dFlags,
    ) -> Self {
        use cobevmoe::ops::conv2d::{conv2d_weights, pack_f16_weights, to_blocked};
        let (images, ci, co, k) = (
            shape.images,
            shape.in_channels,
            shape.out_channels,
            shape.kernel,
        );
        let (oh, ow) = shape.out_size();
        let x = uniform(r, images * ci * shape.in_height * shape.in_width, 1.0);
        let mut torch_w = uniform(r, co * ci * k * k, 0.3);
        let mut bias = uniform(r, co, 0.5);
        if flags.packed {
            // Weights an f16 file holds, read as packed halves.
            for w in &mut torch_w {
                *w = half::f16::from_f32(*w).to_f32();
            }
        }
        if flags.scale {
            // A BatchNorm's scale after the product, either sign: [bias, scale].
            bias.extend(uniform(r, co, 1.5));
        }
        let laid_w = conv2d_weights(&torch_w, co, ci, k, ci, co);
        let w_tensor = if flags.packed {
            let words = pack_f16_weights(&laid_w);
            ctx.tensor_from("w", &[words.len()], &words)
        } else {
            upload(ctx, "w", &laid_w)
        };
        let prior = uniform(r, shape.out_len(), 1.0);
        let laid = |v: &[f32], c: usize, area: usize, blocked: bool| {
            if blocked {
                to_blocked(v, images, c, area)
            } else {
                v.to_vec()
            }
        };
        let lay = |t: cobevmoe::gpu::Tensor, blocked: bool| if blocked { t.blocked() } else { t };
        let tensors = [
            lay(
                upload(
                    ctx,
                    "x",
                    &laid(&x, ci, shape.in_height * shape.in_width, flags.in_blocked),
                ),
                flags.in_blocked,
            ),
            w_tensor,
            upload(ctx, "b", &bias),
            lay(
                upload(ctx, "o", &laid(&prior, co, oh * ow, flags.out_blocked)),
                flags.out_blocked,
            ),
        ];
        Conv2dCase {
            shape,
            flags,
            x,
            torch_w,
            bias,
            prior,
            tensors,
        }
    }

    /// The step of `conv2d` for this case on `ctx` (the bias given when `flags.bias`).
    pub fn step(&self, ctx: &cobevmoe::GpuContext) -> cobevmoe::Result<cobevmoe::gpu::Step> {
        let [x, w, b, out] = &self.tensors;
        let bias = self.flags.bias.then_some(b);
        cobevmoe::ops::conv2d::conv2d(ctx, "conv2d", self.shape, self.flags, x, (w, bias), out)
    }

    /// The step of `conv2d_host` for this case: the weights also on the host, as the layer
    /// keeps them for the Winograd candidates (f32, the scale applied where `flags.scale`).
    pub fn step_host(&self, ctx: &cobevmoe::GpuContext) -> cobevmoe::Result<cobevmoe::gpu::Step> {
        use cobevmoe::ops::conv2d::{conv2d_host, conv2d_weights};
        let (s, f) = (self.shape, self.flags);
        let (ci, co, k) = (s.in_channels, s.out_channels, s.kernel);
        let per = ci * k * k;
        let multiplied: Vec<f32> = self
            .torch_w
            .iter()
            .enumerate()
            .map(|(i, &w)| match f.scale {
                true => (w as f64 * self.bias[co + i / per] as f64) as f32,
                false => w,
            })
            .collect();
        let host = conv2d_weights(&multiplied, co, ci, k, ci, co);
        let [x, w, b, out] = &self.tensors;
        let bias = f.bias.then_some(b);
        conv2d_host(ctx, "conv2d", (s, f), x, (w, bias), Some(&host), out)
    }

    /// What the step wrote, after it ran, against the CPU reference.
    pub fn check(&self, ctx: &cobevmoe::GpuContext, what: &str) {
        use cobevmoe::ops::conv2d::{conv2d_ref, from_blocked};
        let (s, f) = (self.shape, self.flags);
        let (oh, ow) = s.out_size();
        let mut got = ctx.read_f32(self.tensors[3].buffer(), s.out_len()).unwrap();
        if f.out_blocked {
            got = from_blocked(&got, s.images, s.out_channels, oh * ow);
        }
        let want = conv2d_ref(&self.x, &self.torch_w, &self.bias, &self.prior, s, f);
        let layout = (f.in_blocked, f.out_blocked);
        assert_close(
            &format!(
                "{what} {s:?} add={} blocked={layout:?} packed={} scale={}",
                f.add, f.packed, f.scale
            ),
            &got,
            &want,
            1e-4,
        );
    }
}

/// The camera encoder's convs: every kernel size, stride and padding ResNet34 and FAX use, with
/// bias, ReLU and a residual already in the output; odd sizes for ragged pixel tiles; output
/// channels from 4 (lane groups on side-by-side tiles) to 72 (two vec4 columns per lane), maps
/// smaller than a tile (a tile spans images); maps
/// channel-first or channel-blocked on either side; f32 weights and packed f16 ones with a
/// BatchNorm scale.
pub fn conv2d_any_kernel_stride_and_padding_with_bias_relu_and_residual(ctx: &Ctx) {
    conv2d_cases(ctx, None);
}

/// The shape of a conv2d case: images, channels in and out, input size, (kernel, stride,
/// padding).
pub fn conv2d_shape(
    images: usize,
    (ci, co): (usize, usize),
    (h, w): (usize, usize),
    (kernel, stride, padding): (usize, usize, usize),
) -> cobevmoe::ops::conv2d::Conv2dShape {
    cobevmoe::ops::conv2d::Conv2dShape {
        images,
        in_channels: ci,
        out_channels: co,
        in_height: h,
        in_width: w,
        kernel,
        stride,
        padding,
    }
}

/// The conv2d cases on `ctx`, each held to the CPU reference: run by the kernel the profile's
/// rule picks (`forced` None), or by `forced` on a context that forces it (checked per case).
pub fn conv2d_cases(ctx: &cobevmoe::GpuContext, forced: Option<&str>) {
    let mut r = rng(120);
    for (images, ci, co, (h, w), (k, s, pad), add, (in_blocked, out_blocked)) in [
        (2, 4, 8, (19, 23), (7, 2, 3), false, (false, false)),
        (2, 4, 8, (19, 23), (7, 2, 3), false, (true, true)),
        (1, 8, 36, (11, 9), (3, 1, 1), true, (false, false)),
        (1, 8, 36, (11, 9), (3, 1, 1), true, (true, true)),
        (3, 8, 16, (13, 10), (3, 2, 1), false, (true, false)),
        (2, 12, 72, (9, 14), (1, 1, 0), true, (false, true)),
        (2, 8, 4, (15, 8), (1, 2, 0), false, (true, true)),
        (1, 16, 20, (6, 7), (3, 2, 1), true, (false, false)),
        // Maps smaller than a tile (ResNet's layer4): one tile holds all three images.
        (3, 8, 12, (5, 5), (3, 2, 1), true, (true, true)),
        (3, 8, 40, (4, 4), (3, 1, 1), false, (false, false)),
    ] {
        let shape = conv2d_shape(images, (ci, co), (h, w), (k, s, pad));
        // f32 weights, and f16 weights as packed halves with a BatchNorm scale kept apart.
        for packed in [false, true] {
            let flags = conv_case_flags(add, (in_blocked, out_blocked), packed);
            let case = Conv2dCase::new(ctx, &mut r, shape, flags);
            let step = case.step(ctx).unwrap();
            match forced {
                None => run_variant(
                    ctx,
                    step,
                    &cobevmoe::ops::conv2d::candidates(ctx, &shape, &flags),
                    "conv2d_subgroup_texels",
                    "conv2d",
                ),
                Some(kernel) => {
                    assert_eq!(step.kernel, kernel, "{shape:?} {flags:?}");
                    run(ctx, step);
                }
            }
            case.check(ctx, forced.unwrap_or("conv2d"));
        }
    }
}

/// ResNet's 3x3/2 max-pool with padding 1 on odd and even sizes, and a 2x2/2 one; on planes,
/// and on channel-blocked maps (four channels pooled together).
pub fn max_pool_matches_reference_at_the_edges(ctx: &Ctx) {
    use cobevmoe::ops::conv2d::{from_blocked, max_pool, max_pool_ref, pool_out_size, to_blocked};
    let mut r = rng(121);
    for (planes, (h, w), (k, s, pad), blocked) in [
        (3, (9, 12), (3, 2, 1), false),
        (2, (8, 7), (2, 2, 0), false),
        (8, (9, 12), (3, 2, 1), true),
    ] {
        let x = uniform(&mut r, planes * h * w, 2.0);
        let (oh, ow) = pool_out_size((h, w), k, s, pad);
        let laid = if blocked {
            to_blocked(&x, 1, planes, h * w)
        } else {
            x.clone()
        };
        let (bx, bo) = (upload(ctx, "x", &laid), zeros(ctx, "o", planes * oh * ow));
        let groups = if blocked { planes / 4 } else { planes };
        let (bx, bo) = if blocked {
            (bx.blocked(), bo.blocked())
        } else {
            (bx, bo)
        };
        let step = max_pool(ctx, "pool", (groups, (h, w)), (k, s, pad), &bx, &bo).unwrap();
        run(ctx, step);
        let mut got = ctx.read_f32(bo.buffer(), planes * oh * ow).unwrap();
        if blocked {
            got = from_blocked(&got, 1, planes, oh * ow);
        }
        assert_eq!(
            got,
            max_pool_ref(&x, planes, (h, w), (k, s, pad)),
            "max-pool {k}/{s} blocked={blocked}"
        );
    }
}

/// Camera images to the encoder's input: at the model's size (the normalised bytes exactly,
/// the fourth channel zero) and resized up and down (bilinear, half-pixel centres).
pub fn image_prep_normalises_and_resizes_as_the_reference(ctx: &Ctx) {
    use cobevmoe::ops::conv2d::from_blocked;
    use cobevmoe::ops::image::{image_prep, image_prep_ref, pack_bytes};
    use rand::Rng;
    let mut r = rng(122);
    for (images, src, dst, blocked) in [
        (2, (6, 10), (6, 10), false),
        (2, (6, 10), (6, 10), true),
        (1, (7, 9), (12, 10), false),
        (3, (16, 16), (8, 6), true),
    ] {
        let bytes: Vec<u8> = (0..images * src.0 * src.1 * 3)
            .map(|_| r.random())
            .collect();
        let n = images * 4 * dst.0 * dst.1;
        let (bs, bo) = (
            upload(ctx, "src", &pack_bytes(&bytes)),
            upload(ctx, "o", &vec![9.0f32; n]),
        );
        run(
            ctx,
            image_prep(
                ctx,
                "prep",
                (images, src),
                dst,
                &bs,
                &if blocked {
                    bo.clone().blocked()
                } else {
                    bo.clone()
                },
            )
            .unwrap(),
        );
        let mut got = ctx.read_f32(bo.buffer(), n).unwrap();
        if blocked {
            got = from_blocked(&got, images, 4, dst.0 * dst.1);
        }
        assert_close(
            &format!("image prep {src:?} -> {dst:?} blocked={blocked}"),
            &got,
            &image_prep_ref(&bytes, images, src, dst),
            2e-6,
        );
    }
}

/// FAX's standalone BatchNorm + ReLU and PixelUnshuffle(2) against their references.
pub fn bn_relu_and_pixel_unshuffle_match_reference(ctx: &Ctx) {
    use cobevmoe::ops::fax::{bn_relu, bn_relu_ref, pixel_unshuffle, pixel_unshuffle_ref};
    let mut r = rng(123);
    let (batch, c, area) = (3, 5, 14);
    let x = uniform(&mut r, batch * c * area, 2.0);
    let (scale, shift) = (uniform(&mut r, c, 1.5), uniform(&mut r, c, 0.5));
    let (bx, bs, bt, bo) = (
        upload(ctx, "x", &x),
        upload(ctx, "s", &scale),
        upload(ctx, "t", &shift),
        zeros(ctx, "o", x.len()),
    );
    run(
        ctx,
        bn_relu(ctx, "bn", (batch, c, area), &bx, (&bs, &bt), &bo).unwrap(),
    );
    let want = bn_relu_ref(&x, c, area, &scale, &shift);
    assert_close(
        "bn_relu",
        &ctx.read_f32(bo.buffer(), x.len()).unwrap(),
        &want,
        1e-6,
    );
    assert!(
        want.contains(&0.0) && want.iter().any(|&v| v > 0.5),
        "both sides of the ReLU"
    );
    // Channel-blocked (8 channels: two groups of four), as FAX reads ResNet's features.
    {
        use cobevmoe::ops::conv2d::{from_blocked, to_blocked};
        let c = 8;
        let x = uniform(&mut r, batch * c * area, 2.0);
        let (scale, shift) = (uniform(&mut r, c, 1.5), uniform(&mut r, c, 0.5));
        let (bx, bs, bt, bo) = (
            upload(ctx, "x", &to_blocked(&x, batch, c, area)),
            upload(ctx, "s", &scale),
            upload(ctx, "t", &shift),
            zeros(ctx, "o", x.len()),
        );
        run(
            ctx,
            bn_relu(
                ctx,
                "bn",
                (batch, c, area),
                &bx.blocked(),
                (&bs, &bt),
                &bo.clone().blocked(),
            )
            .unwrap(),
        );
        let got = from_blocked(&ctx.read_f32(bo.buffer(), x.len()).unwrap(), batch, c, area);
        assert_close(
            "bn_relu blocked",
            &got,
            &bn_relu_ref(&x, c, area, &scale, &shift),
            1e-6,
        );
    }
    let dims = (2, 3, 6, 10);
    let x = uniform(&mut r, 2 * 3 * 6 * 10, 1.0);
    let (bx, bo) = (upload(ctx, "x", &x), zeros(ctx, "o", x.len()));
    run(
        ctx,
        pixel_unshuffle(ctx, "unshuffle", dims, &bx, &bo).unwrap(),
    );
    assert_eq!(
        ctx.read_f32(bo.buffer(), x.len()).unwrap(),
        pixel_unshuffle_ref(&x, dims)
    );
}

/// The camera-relative embeddings: per-camera rays written channel-first, and a shared BEV grid
/// written token-major onto a per-agent base (each agent's cameras share it).
pub fn camera_embeddings_match_reference_in_both_layouts(ctx: &Ctx) {
    use cobevmoe::ops::fax::{camera_embed, camera_embed_ref, embed_weights, EmbedShape};
    let mut r = rng(124);
    for shape in [
        EmbedShape {
            groups: 6,
            pixels: 35,
            dim: 12,
            inputs: 4,
            shared_dirs: false,
            token_major: None,
        },
        EmbedShape {
            groups: 6,
            pixels: 35,
            dim: 12,
            inputs: 2,
            shared_dirs: true,
            token_major: Some(3),
        },
    ] {
        let dir_sets = if shape.shared_dirs { 1 } else { shape.groups };
        let dirs = uniform(&mut r, dir_sets * shape.pixels * shape.inputs, 20.0);
        let w = uniform(&mut r, shape.dim * shape.inputs, 0.5);
        let b = uniform(&mut r, shape.dim, 0.5);
        let cam = uniform(&mut r, shape.groups * shape.dim, 1.0);
        let base = uniform(
            &mut r,
            shape.groups.div_ceil(3) * shape.pixels * shape.dim,
            1.0,
        );
        let n = shape.groups * shape.pixels * shape.dim;
        let laid = embed_weights(&w, shape.dim, shape.inputs);
        let bufs = [&dirs, &laid, &b, &cam, &base].map(|v| upload(ctx, "in", v));
        // With its bias and without (the image embedding has none: the kernel must not read one).
        for bias in [true, false] {
            let bo = zeros(ctx, "o", n);
            let base_len = shape
                .token_major
                .map(|div| shape.groups / div * shape.pixels * shape.dim);
            let base_t = base_len.map(|n| bufs[4].view(&[n]).unwrap());
            let weights_t = bufs[1].view(&[shape.dim, 4]).unwrap();
            let inputs = cobevmoe::ops::fax::EmbedInputs {
                dirs: &bufs[0],
                weights: &weights_t,
                bias: bias.then_some(&bufs[2]),
                cam: &bufs[3],
                base: base_t.as_ref(),
            };
            let step = camera_embed(ctx, "embed", shape, inputs, &bo).unwrap();
            run(ctx, step);
            let b = if bias { b.clone() } else { vec![0.0; b.len()] };
            let want = camera_embed_ref(shape, &dirs, &w, &b, &cam, &base);
            assert_close(
                &format!("camera embed {shape:?} bias={bias}"),
                &ctx.read_f32(bo.buffer(), n).unwrap(),
                &want,
                2e-6,
            );
        }
    }
}

/// FAX's BEV queries from the grid's embedding computed at load: the same as the camera
/// embedding of the grid itself (its CPU reference, from the grid), for 1 and 2 agents.
pub fn bev_query_projections_match_layer_norm_then_linear(ctx: &Ctx) {
    use cobevmoe::ops::fax::{
        bev_embed_table, bev_query_proj, bev_query_proj_ref, bev_query_proj_tables, bev_query_ref,
        camera_embed_ref, project_rows, w_gamma, EmbedShape,
    };
    let mut r = rng(127);
    // 37 cells: a ragged last workgroup; bases offset from zero (the kernel's variance comes
    // from sums of squares taken relative to each row's first value, the reference's from the
    // centred values: without the shift, an offset of 2 was 6.7e-6 off).
    for (groups, base_div, pixels, dim, inner, offset) in [
        (4, 4, 37, 16, 12, 0.0),
        (6, 3, 70, 8, 16, 2.0),
        (2, 1, 9, 32, 32, 0.5),
    ] {
        // The table as the encoder makes it at load: bev_embed of a BEV grid.
        let grid = uniform(&mut r, pixels * 2, 20.0);
        let (wg, bg) = (uniform(&mut r, dim * 2, 0.5), uniform(&mut r, dim, 0.5));
        let table = bev_embed_table(&wg, &bg, &grid, dim);
        let cam = uniform(&mut r, groups * dim, 1.0);
        let base: Vec<f32> = uniform(&mut r, groups / base_div * pixels * dim, 1.0)
            .iter()
            .map(|v| v + offset)
            .collect();
        let gamma: Vec<f32> = uniform(&mut r, dim, 0.5).iter().map(|v| 1.0 + v).collect();
        let beta = uniform(&mut r, dim, 0.3);
        let w = uniform(&mut r, inner * dim, 0.4);
        let bias = uniform(&mut r, inner, 0.2);
        let proj = w_gamma(&w, &gamma);
        let (ptable, affine) = bev_query_proj_tables(&table, (&w, &proj), &beta, Some(&bias));
        // The cameras' projections after the cameras in one buffer, as the encoder keeps them.
        let cam_then_pcam = [cam.clone(), project_rows(&cam, &proj, dim)].concat();
        let pbase = project_rows(&base, &proj, dim);
        let bufs =
            [&table, &cam_then_pcam, &base, &ptable, &pbase, &affine].map(|v| upload(ctx, "in", v));
        let cams = bufs[1].view(&[groups, dim]).unwrap();
        let out = zeros(ctx, "o", groups * pixels * inner);
        let shape = (groups, pixels, dim, base_div);
        run(
            ctx,
            bev_query_proj(
                ctx,
                "q",
                shape,
                (inner, 1e-5),
                (&bufs[0], &cams, &bufs[2]),
                (&bufs[3], (&bufs[1], groups * dim), &bufs[4], &bufs[5]),
                &out,
            )
            .unwrap(),
        );
        let got = ctx.read_f32(out.buffer(), groups * pixels * inner).unwrap();
        // The reference's queries are those camera_embed makes from the grid itself.
        let embed = EmbedShape {
            groups,
            pixels,
            dim,
            inputs: 2,
            shared_dirs: true,
            token_major: Some(base_div),
        };
        assert_close(
            "BEV queries from the table against the grid's",
            &bev_query_ref(shape, &table, &cam, &base),
            &camera_embed_ref(embed, &grid, &wg, &bg, &cam, &base),
            2e-6,
        );
        let want = bev_query_proj_ref(
            shape,
            (&table, &cam, &base),
            (&gamma, &beta, 1e-5),
            &w,
            Some(&bias),
        );
        assert_close(
            &format!("projected BEV queries {shape:?} -> {inner}, offset {offset}"),
            &got,
            &want,
            2e-6,
        );
    }
    // A width that is no multiple of 4 is refused by name.
    let t = zeros(ctx, "t", 6);
    match bev_query_proj(
        ctx,
        "q",
        (1, 2, 4, 1),
        (6, 1e-5),
        (&t, &t, &t),
        (&t, (&t, 0), &t, &t),
        &t,
    ) {
        Err(e) => assert!(e.to_string().contains("multiples of 4"), "{e}"),
        Ok(_) => panic!("a width of 6 was taken"),
    }
}

/// FAX's cross-view attention: window and grid (dilated) key partitions, one or several query
/// cameras (averaged), square and non-square window pairings.
pub fn cross_view_attention_matches_reference_for_windows_and_grids(ctx: &Ctx) {
    use cobevmoe::ops::cross_attention::{cross_attention, cross_attention_ref, CrossShape};
    let mut r = rng(125);
    for (q_cams, bev, q_win, feat, k_win, grid) in [
        (3, (8, 12), (4, 4), (6, 9), (3, 3), false),
        (4, (8, 12), (4, 4), (6, 9), (3, 3), false),
        (1, (8, 12), (4, 4), (6, 9), (3, 3), true),
        (2, (8, 12), (2, 6), (8, 4), (2, 2), true),
        (1, (8, 12), (2, 6), (8, 4), (2, 2), false),
    ] {
        let s = CrossShape {
            agents: 2,
            q_cams,
            k_cams: 3,
            heads: 2,
            dim_head: 8,
            bev,
            q_win,
            feat,
            k_win,
            grid,
        };
        let row = s.heads * s.dim_head;
        let q = uniform(&mut r, s.agents * q_cams * bev.0 * bev.1 * row, 1.5);
        let k = uniform(&mut r, s.agents * s.k_cams * feat.0 * feat.1 * row, 1.5);
        let v = uniform(&mut r, k.len(), 1.0);
        let n = s.agents * bev.0 * bev.1 * row;
        let (bq, bk, bv, bo) = (
            upload(ctx, "q", &q),
            upload(ctx, "k", &k),
            upload(ctx, "v", &v),
            zeros(ctx, "o", n),
        );
        run_variant(
            ctx,
            cross_attention(ctx, "cross", s, (&bq, &bk, &bv), &bo).unwrap(),
            &cobevmoe::ops::cross_attention::candidates(ctx, s),
            // a lane's four query rows hold whole cells: 1, 2 or 4 cameras, not 3
            if q_cams == 3 {
                "cross_attention"
            } else {
                "cross_attention_subgroup"
            },
            "cross_attention",
        );
        let want = cross_attention_ref(s, &q, &k, &v);
        assert_close(
            &format!("cross attention {s:?}"),
            &ctx.read_f32(bo.buffer(), n).unwrap(),
            &want,
            2e-6,
        );
    }
}

/// Ops take typed tensors and check them when the schedule is built: handed swapped or
/// undersized tensors, they name the op, the binding and the tensor, before any GPU work.
pub fn ops_refuse_tensors_of_the_wrong_size_by_name(ctx: &Ctx) {
    use cobevmoe::ops::fax::{camera_embed, EmbedInputs, EmbedShape};
    let shape = EmbedShape {
        groups: 2,
        pixels: 6,
        dim: 8,
        inputs: 4,
        shared_dirs: false,
        token_major: None,
    };
    let dirs = zeros(ctx, "rays", 2 * 6 * 4);
    let weights = ctx.tensor("img_embed.weight", &[8, 4]);
    let cam = zeros(ctx, "centres", 2 * 8);
    let out = zeros(ctx, "key", 2 * 6 * 8);
    let step = |dirs, cam| {
        let inputs = EmbedInputs {
            dirs,
            weights: &weights,
            bias: None,
            cam,
            base: None,
        };
        camera_embed(ctx, "img_embed", shape, inputs, &out)
    };
    assert!(step(&dirs, &cam).is_ok());
    // The rays and the camera centres swapped: both are [2, ...] and nothing else would notice.
    let err = step(&cam, &dirs).err().unwrap().to_string();
    assert!(
        err.contains("img_embed: dirs `centres`") && err.contains("needs 48"),
        "{err}"
    );
    // A linear layer's input of the wrong width, and a LayerNorm's of the wrong rows.
    let w = GemmWeight::from_torch_f32(ctx, "w", &[0.0; 8 * 12], 8, 12);
    let (a, c) = (zeros(ctx, "x", 5 * 12), zeros(ctx, "y", 4 * 8));
    let err = gemm(ctx, "fc", &a, &w, None, &c, Epilogue::NONE)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("fc: C `y`") && err.contains("needs 40"),
        "{err}"
    );
    let x = ctx.tensor("x", &[3, 8]);
    let (g, b, y) = (zeros(ctx, "g", 8), zeros(ctx, "b", 4), zeros(ctx, "y", 24));
    let err = layer_norm(ctx, "norm", &x, (&g, &b), &y, 1e-5)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("norm: beta `b` is [4]"), "{err}");
}

/// PillarVFE and the scatter (the LiDAR encoder's first steps) on pillars of 1 to T points
/// (full ones take no ReLU(bias) floor), fewer pillars this frame than the buffers hold (the
/// rows past them untouched), negative and positive biases; the scatter over a table with
/// empty cells.
pub fn pillar_features_and_scatter_match_reference(ctx: &Ctx) {
    use cobevmoe::ops::pillars::{
        pillar_features, pillar_features_ref, pillar_scatter, pillar_scatter_ref, PillarShape,
        AUGMENTED,
    };
    let mut r = rng(150);
    let (capacity, slots, channels, pillars) = (37, 5, 24, 29);
    let (nx, ny) = (16, 11);
    let shape = PillarShape {
        capacity,
        slots,
        channels,
        voxel: [0.4, 0.4, 5.0],
        centre0: [-3.0, -2.0, -1.0],
    };
    let mut starts = vec![0u32];
    let mut coords = vec![0u32; 2 * capacity];
    let mut table = vec![u32::MAX; nx * ny];
    let mut points = Vec::new();
    for m in 0..pillars {
        let n = 1 + (m * 7) % slots;
        let cell = (m * 37) % (nx * ny);
        table[cell] = m as u32;
        coords[2 * m] = (cell / nx) as u32;
        coords[2 * m + 1] = (cell % nx) as u32;
        for _ in 0..n {
            let cx = (cell % nx) as f32 * 0.4 - 3.0;
            let cy = (cell / nx) as f32 * 0.4 - 2.0;
            let u = uniform(&mut r, 4, 1.0);
            points.extend([
                cx + 0.2 * u[0],
                cy + 0.2 * u[1],
                -1.0 + 2.0 * u[2],
                0.5 + 0.5 * u[3],
            ]);
        }
        starts.push(starts[m] + n as u32);
    }
    starts.resize(capacity + 1, *starts.last().unwrap());
    let weight = uniform(&mut r, channels * AUGMENTED, 0.8);
    let bias = uniform(&mut r, channels, 0.5);
    let t = |name: &str, d: &[u32]| upload(ctx, name, d);
    let (bp, bs, bc, bf) = (
        upload(ctx, "points", &points),
        t("starts", &starts),
        t("coords", &coords),
        t("frame", &[pillars as u32, 0, 0, 0]),
    );
    let (bw, bb) = (upload(ctx, "w", &weight), upload(ctx, "b", &bias));
    let out = upload(ctx, "out", &vec![-7.0f32; capacity * channels]);
    run(
        ctx,
        pillar_features(ctx, "pfn", shape, (&bp, &bs, &bc, &bf), (&bw, &bb), &out).unwrap(),
    );
    let got = ctx.read_f32(out.buffer(), capacity * channels).unwrap();
    let want = pillar_features_ref(
        shape,
        (&points, &starts, &coords),
        pillars,
        (&weight, &bias),
    );
    assert_close("pillar_features", &got[..pillars * channels], &want, 1e-5);
    assert!(
        got[pillars * channels..].iter().all(|&v| v == -7.0),
        "rows past the frame's pillars"
    );
    // a full pillar (n = T) takes no floor: some of its channels are 0 where the bias is > 0
    assert!((0..pillars).any(|m| 1 + (m * 7) % slots == slots));
    // into the second canvas of two: the first untouched
    let canvas = upload(ctx, "canvas", &vec![5.0f32; 2 * channels * nx * ny]);
    run(
        ctx,
        pillar_scatter(
            ctx,
            "scatter",
            (channels, 1),
            &t("table", &table),
            &out,
            &canvas,
        )
        .unwrap(),
    );
    let got_canvas = ctx
        .read_f32(canvas.buffer(), 2 * channels * nx * ny)
        .unwrap();
    assert!(got_canvas[..channels * nx * ny].iter().all(|&v| v == 5.0));
    assert_eq!(
        &got_canvas[channels * nx * ny..],
        &pillar_scatter_ref(channels, &table, &got)[..]
    );
}

/// PixelShuffle into a channel range of a wider map (the LiDAR deblocks' concat), the other
/// channels untouched; scales 1, 2 and 4.
pub fn pixel_shuffle_into_a_channel_range_matches_reference(ctx: &Ctx) {
    use cobevmoe::ops::fax::{pixel_shuffle, pixel_shuffle_ref, ChannelRange};
    let mut r = rng(151);
    for (batch, c, (h, w), s, total, offset) in [
        (2, 3, (5, 7), 2, 8, 4),
        (1, 4, (3, 2), 4, 12, 0),
        (2, 5, (4, 3), 1, 5, 0),
    ] {
        let x = uniform(&mut r, batch * c * s * s * h * w, 1.0);
        let area = h * s * w * s;
        let out = upload(ctx, "out", &vec![9.0f32; batch * total * area]);
        run(
            ctx,
            pixel_shuffle(
                ctx,
                "shuffle",
                (batch, c, h, w),
                s,
                ChannelRange { total, offset },
                &upload(ctx, "x", &x),
                &out,
            )
            .unwrap(),
        );
        let got = ctx.read_f32(out.buffer(), batch * total * area).unwrap();
        let want = pixel_shuffle_ref(&x, (batch, c, h, w), s);
        for b in 0..batch {
            for ch in 0..total {
                let plane = &got[(b * total + ch) * area..(b * total + ch + 1) * area];
                if (offset..offset + c).contains(&ch) {
                    let k = b * c + ch - offset;
                    assert_eq!(
                        plane,
                        &want[k * area..(k + 1) * area],
                        "batch {b} channel {ch}"
                    );
                } else {
                    assert!(
                        plane.iter().all(|&v| v == 9.0),
                        "channel {ch} outside the range"
                    );
                }
            }
        }
    }
}
