//! Kernels chosen by measurement (`gpu::tuning`, `ops::kernels::choose_measured`): a measured
//! choice is remembered on disk and read back by the next context (which measures nothing), a
//! corrupt file is ignored with one warning and rewritten, a forced kernel runs, a forced kernel
//! the problem cannot run is refused by name; the pipelines a run asked for are made by the next
//! start on a thread of its own; every choice computes what the CPU reference does.

mod common;

use cobevmoe::gpu::tuning::Origin;
use cobevmoe::gpu::{ContextOptions, Step, TuningOptions};
use cobevmoe::ops::conv::{conv3x3, conv3x3_ref, conv_weights_for_kernel, ConvFlags, ConvShape};
use cobevmoe::GpuContext;
use common::{assert_close, assert_close_padded, rng, uniform, uniform_f16, upload, zeros};

fn context(tuning: TuningOptions) -> GpuContext {
    GpuContext::with_options(ContextOptions {
        tuning: Some(tuning),
        ..Default::default()
    })
    .expect("a GPU adapter (install mesa-vulkan-drivers)")
}

/// A measuring context (no choice file) that runs `kernel` for `op`.
fn forced(op: &str, kernel: &str) -> GpuContext {
    context(TuningOptions {
        force: vec![(op.into(), kernel.into())],
        ..TuningOptions::measure(None)
    })
}

/// A 3x3 conv (bias, ReLU) on `ctx`, checked against the CPU reference; the kernel it ran.
fn conv_on(ctx: &GpuContext) -> cobevmoe::Result<&'static str> {
    let (shape, flags) = shape();
    let (ci, co, h, w) = (
        shape.in_channels,
        shape.out_channels,
        shape.height,
        shape.width,
    );
    let mut r = rng(7);
    let x = uniform(&mut r, ci * h * w, 1.0);
    let torch_w = uniform(&mut r, co * ci * 9, 0.4);
    let bias = uniform(&mut r, co, 0.5);
    let (kw, kb) = conv_weights_for_kernel(&torch_w, &bias, ci, co, false);
    let (bx, bw, bb) = (
        upload(ctx, "x", &x),
        upload(ctx, "w", &kw),
        upload(ctx, "b", &kb),
    );
    // Off at load, as a frame's per-set flags are: the measurement must not rely on them.
    let enabled = upload(ctx, "enabled", &[0.0f32]);
    let out = zeros(ctx, "out", co * h * w);
    let step: Step = conv3x3(
        ctx,
        "conv",
        shape,
        flags,
        &bx,
        (&bw, &enabled, Some(&bb)),
        &out,
    )?;
    ctx.queue
        .write_buffer(enabled.buffer(), 0, bytemuck::cast_slice(&[1.0f32]));
    let mut s = cobevmoe::gpu::Schedule::new();
    let kernel = step.kernel;
    s.push(step);
    s.run(ctx)?;
    let got = ctx.read_f32(out.buffer(), co * h * w)?;
    let want = conv3x3_ref(&x, &torch_w, Some(&bias), &[1.0], ci, co, h, w, flags);
    assert_close(&format!("conv by {kernel}"), &got, &want, 1e-4);
    Ok(kernel)
}

fn shape() -> (ConvShape, ConvFlags) {
    (
        ConvShape {
            sets: 1,
            in_channels: 8,
            out_channels: 8,
            height: 8,
            width: 16,
        },
        ConvFlags {
            bias: true,
            relu: true,
            ..Default::default()
        },
    )
}

fn candidates(ctx: &GpuContext) -> Vec<&'static str> {
    let (s, f) = shape();
    cobevmoe::ops::conv::candidates(ctx, &s, f)
        .iter()
        .map(|c| c.kernel)
        .collect()
}

fn temp(name: &str) -> std::path::PathBuf {
    common::temp_dir(&format!("tuning-{name}"))
}

#[test]
fn a_measured_choice_is_remembered_and_the_next_start_measures_nothing() {
    let dir = temp("remember");
    let first = context(TuningOptions::measure(Some(dir.clone())));
    let kernel = conv_on(&first).unwrap();
    let used = first.tuner().used();
    assert_eq!(used.len(), 1, "{used:?}");
    assert_eq!(used[0].1, kernel);
    // Measured among the rule's family (subgroup kernels where the rule picks one).
    let (s, f) = shape();
    let all = cobevmoe::ops::conv::candidates(&first, &s, f);
    let rule = cobevmoe::ops::kernels::choose(&first, &all);
    let family = all
        .iter()
        .filter(|c| c.subgroup.is_some() == rule.subgroup.is_some())
        .count();
    if family < 2 {
        // One candidate of its family on this adapter: nothing to measure.
        assert_eq!(used[0].2, Origin::Rule, "{used:?}");
        return;
    }
    assert_eq!(used[0].2, Origin::Measured, "{used:?}");
    let remembered = first.tuner().remembered();
    assert_eq!(remembered[0].1.micros.len(), family);
    first.tuner().save().unwrap();
    let path = first.tuner().path().unwrap().to_path_buf();
    assert!(
        path.starts_with(&dir) && path.exists(),
        "{}",
        path.display()
    );
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("conv3x3 ConvShape"), "{text}");
    drop(first);

    let second = context(TuningOptions::measure(Some(dir.clone())));
    assert!(second.tuner().take_warning().is_none());
    assert_eq!(conv_on(&second).unwrap(), kernel);
    assert_eq!(second.tuner().measured(), 0);
    assert_eq!(second.tuner().used()[0].2, Origin::Cached);
    assert!(second.tuner().report().contains(kernel));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_choice_made_among_fewer_kernels_than_listed_now_is_measured_again() {
    let dir = temp("fewer");
    let first = context(TuningOptions::measure(Some(dir.clone())));
    let kernel = conv_on(&first).unwrap();
    if first.tuner().used()[0].2 != Origin::Measured {
        return; // one candidate of its family on this adapter: nothing is measured
    }
    first.tuner().save().unwrap();
    let path = first.tuner().path().unwrap().to_path_buf();
    drop(first);
    // As a file written before a candidate was listed for the shape: one of the others'
    // times taken out.
    let mut file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let choices = file["choices"].as_object_mut().unwrap();
    let (_, choice) = choices.iter_mut().next().unwrap();
    let micros = choice["micros"].as_object_mut().unwrap();
    let other = micros.keys().find(|k| *k != kernel).unwrap().clone();
    micros.remove(&other);
    std::fs::write(&path, serde_json::to_string(&file).unwrap()).unwrap();

    let second = context(TuningOptions::measure(Some(dir.clone())));
    conv_on(&second).unwrap();
    assert_eq!(second.tuner().measured(), 1, "{:?}", second.tuner().used());
    let remembered = second.tuner().remembered();
    assert!(
        remembered[0].1.micros.contains_key(&other),
        "{remembered:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_corrupt_choice_file_is_ignored_once_and_rewritten() {
    let dir = temp("corrupt");
    let probe = context(TuningOptions::measure(Some(dir.clone())));
    let path = probe.tuner().path().unwrap().to_path_buf();
    drop(probe);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(&path, b"\x00\x01 not a choice file").unwrap();
    let ctx = context(TuningOptions::measure(Some(dir.clone())));
    let warning = ctx.tuner().take_warning().expect("one warning");
    assert!(warning.contains(&path.display().to_string()), "{warning}");
    assert!(ctx.tuner().take_warning().is_none());
    conv_on(&ctx).unwrap();
    ctx.tuner().save().unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("\"format\": 1"), "{text}");
    let again = context(TuningOptions::measure(Some(dir.clone())));
    assert!(again.tuner().take_warning().is_none());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_pipelines_a_run_asked_for_are_made_by_the_next_start_before_it_asks() {
    let dir = temp("prepared");
    let first = context(TuningOptions::measure(Some(dir.clone())));
    let ran = conv_on(&first).unwrap();
    first.save_caches();
    let path = first.tuner().path().unwrap().to_path_buf();
    drop(first);
    let text = std::fs::read_to_string(&path).unwrap();
    // Only the kernel that runs (and the copy that writes its weights' texel copy at build):
    // the candidates that lost were measured, never run.
    let file: serde_json::Value = serde_json::from_str(&text).unwrap();
    let remembered: Vec<&str> = file["pipelines"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["shader"].as_str().unwrap())
        .collect();
    assert!(candidates(&context(TuningOptions::rule())).len() >= 2);
    let expected: &[&str] = if ran.ends_with("_texels") {
        &["to_texels", ran]
    } else {
        &[ran]
    };
    assert_eq!(remembered, expected, "{text}");

    // The next start makes them on a thread of its own; its build then finds them made.
    let second = std::sync::Arc::new(context(TuningOptions::measure(Some(dir.clone()))));
    assert_eq!(second.pipeline_count(), 0);
    second
        .create_remembered_pipelines()
        .expect("a remembered list")
        .join()
        .unwrap();
    let made = second.pipeline_count();
    assert!(made >= 1);
    conv_on(&second).unwrap();
    assert_eq!(second.pipeline_count(), made, "nothing made twice");
    drop(second);

    // A kernel this engine does not know, or defines its source cannot take, is skipped.
    let mut file: serde_json::Value = serde_json::from_str(&text).unwrap();
    file["pipelines"].as_array_mut().unwrap().insert(
        0,
        serde_json::json!({"shader": "no_such_kernel", "defines": {}}),
    );
    file["pipelines"]
        .as_array_mut()
        .unwrap()
        .insert(1, serde_json::json!({"shader": "gemm", "defines": {}}));
    std::fs::write(&path, file.to_string()).unwrap();
    let third = std::sync::Arc::new(context(TuningOptions::measure(Some(dir.clone()))));
    assert!(third.tuner().take_warning().is_none());
    third.create_remembered_pipelines().unwrap().join().unwrap();
    assert_eq!(third.pipeline_count(), made);
    conv_on(&third).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_forced_kernel_runs_and_one_the_problem_cannot_run_is_refused() {
    for kernel in [
        "conv3x3",
        "conv3x3_rows",
        "conv3x3_subgroup",
        "conv3x3_rows_texels",
        "conv3x3_subgroup_texels",
        "gemm",
    ] {
        let ctx = forced("conv3x3", kernel);
        let runnable = candidates(&ctx).contains(&kernel);
        match conv_on(&ctx) {
            Ok(ran) => {
                assert!(runnable);
                assert_eq!(ran, kernel);
                assert_eq!(ctx.tuner().used()[0].2, Origin::Forced);
            }
            Err(e) => {
                assert!(!runnable, "{e}");
                let m = e.to_string();
                assert!(m.contains("COBEVMOE_KERNEL") && m.contains(kernel), "{m}");
            }
        }
    }
}

#[test]
fn the_pipeline_cache_is_written_and_read_back_where_the_adapter_has_one() {
    let dir = temp("pipelines");
    let ctx = context(TuningOptions::measure(Some(dir.clone())));
    conv_on(&ctx).unwrap();
    ctx.save_caches();
    assert!(ctx.tuner().take_warning().is_none());
    let Some(path) = ctx.pipeline_cache_file().map(|p| p.to_path_buf()) else {
        assert!(!ctx.features.contains(wgpu::Features::PIPELINE_CACHE));
        return;
    };
    assert!(
        path.starts_with(&dir) && path.exists(),
        "{}",
        path.display()
    );
    drop(ctx);
    // Read back by the next start (and a damaged file is no error: the driver starts empty).
    let again = context(TuningOptions::measure(Some(dir.clone())));
    conv_on(&again).unwrap();
    drop(again);
    std::fs::write(&path, b"garbage").unwrap();
    let damaged = context(TuningOptions::measure(Some(dir.clone())));
    conv_on(&damaged).unwrap();
    damaged.save_caches();
    assert_ne!(std::fs::read(&path).unwrap(), b"garbage", "rewritten");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Winograd's F(2x2, 3x3) (`conv2d_winograd`, a conv2d candidate only measurement picks) forced
/// on 3x3 stride-1 convs of channel-blocked maps (f32 weights, and f16 ones packed with a
/// scale) and of channel-first ones (packed): ragged tiles at odd sizes, maps of fewer tiles
/// than a workgroup holds (its tiles span images), lane groups sharing
/// tiles where the map has few channels, idle lanes past the last channel, bias, residual and
/// ReLU; held to the CPU reference. Mixed layouts, channel-first maps with f32 weights and
/// stride 2 do not list it, and forcing it there is refused by name.
/// (Two tests, so that the test threads compile the two layouts' pipelines side by side: each
/// is minutes when Mesa's shader cache is cold.)
#[test]
fn the_winograd_conv_matches_the_reference_on_channel_blocked_maps() {
    winograd_cases(
        WINOGRAD,
        &[
            (1, 8, 36, (11, 9), (1, true), (true, true)),
            (2, 4, 8, (7, 6), (1, false), (true, true)),
            (2, 12, 20, (5, 13), (1, true), (true, true)),
            (1, 64, 64, (16, 16), (1, false), (true, true)),
            // Maps of a few tiles (ResNet's layer4): a workgroup's tiles span the images.
            (3, 8, 12, (4, 4), (1, true), (true, true)),
            (4, 16, 8, (3, 5), (1, false), (true, true)),
            // Not candidates: mixed layouts, stride 2.
            (1, 8, 36, (11, 9), (1, true), (true, false)),
            (1, 8, 8, (9, 9), (2, false), (true, true)),
        ],
    );
}

#[test]
fn the_winograd_conv_matches_the_reference_on_channel_first_maps() {
    // FAX's BEV maps: a candidate with packed weights only.
    winograd_cases(
        WINOGRAD,
        &[
            (1, 8, 36, (11, 9), (1, true), (false, false)),
            (1, 32, 8, (10, 7), (1, false), (false, false)),
        ],
    );
}

/// Images, channels in and out, size, (stride, residual), (input, output channel-blocked).
type WinogradCase = (
    usize,
    usize,
    usize,
    (usize, usize),
    (usize, bool),
    (bool, bool),
);

/// The Winograd kernel reading its weights from the buffer and from their texel copy.
const WINOGRAD: [&str; 2] = ["conv2d_winograd", "conv2d_winograd_texels"];

/// Every case on the buffer kernel; the first two on the texel twin (the same code but the
/// weights' fetch: each layout and storage is minutes of compile where Mesa's cache is cold).
fn winograd_cases(kernels: [&str; 2], cases: &[WinogradCase]) {
    winograd_cases_of(kernels[0], cases);
    winograd_cases_of(kernels[1], &cases[..2.min(cases.len())]);
}

fn winograd_cases_of(kernel: &str, cases: &[WinogradCase]) {
    use cobevmoe::ops::conv2d::candidates;
    use common::kernel_cases::{conv2d_shape, conv_case_flags, Conv2dCase};
    let ctx = forced("conv2d", kernel);
    let mut r = rng(130);
    for &(images, ci, co, (h, w), (stride, add), (in_blocked, out_blocked)) in cases {
        let shape = conv2d_shape(images, (ci, co), (h, w), (3, stride, 1));
        // f32 weights, and f16 weights as packed halves with a BatchNorm scale kept apart.
        for packed in [false, true] {
            let flags = conv_case_flags(add, (in_blocked, out_blocked), packed);
            let listed = candidates(&ctx, &shape, &flags)
                .iter()
                .any(|c| c.kernel == kernel);
            let case = Conv2dCase::new(&ctx, &mut r, shape, flags);
            let step = case.step(&ctx);
            let applies = stride == 1
                && ((in_blocked && out_blocked) || (!in_blocked && !out_blocked && packed));
            if !applies {
                assert!(!listed, "Winograd listed for {shape:?} {flags:?}");
                let m = step
                    .err()
                    .expect("a forced kernel the shape cannot run")
                    .to_string();
                assert!(m.contains(kernel), "{m}");
                continue;
            }
            assert!(listed || cobevmoe::ops::kernels::subgroup_size(&ctx).is_none());
            let Ok(step) = step else {
                // No subgroups on this adapter: the kernel is not a candidate, and forcing it says so.
                continue;
            };
            assert_eq!(step.kernel, kernel);
            let mut s = cobevmoe::gpu::Schedule::new();
            s.push(step);
            s.run(&ctx).unwrap();
            case.check(&ctx, "winograd");
        }
    }
}

/// The camera encoder's 3x3 stride-1 convs by Winograd's transforms around a batched GEMM
/// (`ops::winograd`, F(2x2, 3x3) and F(4x4, 3x3): conv2d candidates where the layer keeps its
/// weights on the host), forced in turn on channel-blocked maps (ResNet's) and channel-first
/// ones (FAX's): several images whose tiles are one run of the products' rows, sides that are
/// not multiples of the tile, a map smaller than a tile, f32 weights and packed f16 ones with a
/// BatchNorm scale (applied to the host's copy), bias, what the output held (ResNet's
/// identity) and ReLU; held to the CPU reference. Without the host's weights, with mixed
/// layouts, stride 2 or more than 256 channels they are not listed, and forcing them is
/// refused by name. Without subgroups F(4x4) runs on the portable GEMM.
#[test]
fn the_transform_and_gemm_winograd_convs_match_the_reference() {
    use cobevmoe::ops::conv2d::{candidates, candidates_with};
    use common::kernel_cases::{conv2d_shape, conv_case_flags, Conv2dCase};
    for kernel in ["conv3x3_winograd", "conv3x3_winograd_f4"] {
        let ctx = forced("conv2d", kernel);
        let mut r = rng(150);
        for (images, ci, co, (h, w), add, blocked) in [
            (3, 8, 12, (9, 11), true, true),
            (2, 16, 8, (8, 8), false, true),
            (4, 8, 16, (3, 2), true, true),
            (1, 12, 20, (10, 7), false, false),
            (2, 8, 8, (6, 9), true, false),
        ] {
            let shape = conv2d_shape(images, (ci, co), (h, w), (3, 1, 1));
            for packed in [false, true] {
                let flags = conv_case_flags(add, (blocked, blocked), packed);
                assert!(candidates_with(&ctx, &shape, &flags, true)
                    .iter()
                    .any(|c| c.kernel == kernel));
                assert!(!candidates(&ctx, &shape, &flags)
                    .iter()
                    .any(|c| c.kernel == kernel));
                let case = Conv2dCase::new(&ctx, &mut r, shape, flags);
                let step = case.step_host(&ctx).unwrap();
                assert_eq!(step.kernel, kernel);
                assert_eq!(
                    step.dispatches(),
                    3,
                    "input transform, products, output transform"
                );
                let mut s = cobevmoe::gpu::Schedule::new();
                s.push(step);
                s.run(&ctx).unwrap();
                case.check(&ctx, kernel);
            }
        }
        // Not candidates: mixed layouts, stride 2, more than 256 channels, no host weights.
        for (shape, layout) in [
            (conv2d_shape(1, (8, 8), (6, 6), (3, 1, 1)), (true, false)),
            (conv2d_shape(1, (8, 8), (6, 6), (3, 2, 1)), (true, true)),
            (conv2d_shape(1, (260, 8), (4, 4), (3, 1, 1)), (true, true)),
        ] {
            let flags = conv_case_flags(false, layout, false);
            assert!(!candidates_with(&ctx, &shape, &flags, true)
                .iter()
                .any(|c| c.kernel == kernel));
            let case = Conv2dCase::new(&ctx, &mut r, shape, flags);
            let m = case.step_host(&ctx).err().expect("refused").to_string();
            assert!(m.contains(kernel), "{m}");
        }
        let shape = conv2d_shape(1, (8, 8), (6, 6), (3, 1, 1));
        let case = Conv2dCase::new(
            &ctx,
            &mut r,
            shape,
            conv_case_flags(false, (true, true), false),
        );
        let m = case.step(&ctx).err().expect("refused").to_string();
        assert!(m.contains(kernel), "{m}");
    }
    // Without subgroups: the portable family's candidates (the tiled GEMM for the products).
    let ctx = GpuContext::with_options(ContextOptions {
        allow_subgroups: false,
        tuning: Some(TuningOptions {
            force: vec![("conv2d".into(), "conv3x3_winograd_f4".into())],
            ..TuningOptions::measure(None)
        }),
        ..Default::default()
    })
    .unwrap();
    let mut r = rng(151);
    for (images, blocked) in [(2, true), (1, false)] {
        let shape = conv2d_shape(images, (8, 12), (9, 7), (3, 1, 1));
        let flags = conv_case_flags(true, (blocked, blocked), true);
        let case = Conv2dCase::new(&ctx, &mut r, shape, flags);
        let step = case.step_host(&ctx).unwrap();
        assert_eq!(step.kernel, "conv3x3_winograd_f4");
        let mut s = cobevmoe::gpu::Schedule::new();
        s.push(step);
        s.run(&ctx).unwrap();
        case.check(&ctx, "conv3x3_winograd_f4 without subgroups");
    }
}

/// 1x1 convs of channel-first maps as row strips (`conv2d_pointwise`, FAX's bottlenecks and
/// projections; a conv2d candidate only measurement picks), reading the weights from the buffer
/// and from their texel copy, forced in turn: several images, output channels fewer than a
/// lane's 32, between blocks and past two, f32 weights and packed f16 ones with a scale, bias,
/// what the output held and ReLU; held to the CPU reference. Blocked maps, areas that are no
/// multiple of 4 and strides do not list it, and forcing it there is refused by name.
#[test]
fn the_pointwise_conv_matches_the_reference() {
    use cobevmoe::ops::conv2d::candidates;
    use common::kernel_cases::{conv2d_shape, conv_case_flags, Conv2dCase};
    for kernel in ["conv2d_pointwise", "conv2d_pointwise_texels"] {
        let ctx = forced("conv2d", kernel);
        let mut r = rng(160);
        for (images, ci, co, (h, w), add) in [
            (1, 8, 36, (6, 6), true),
            (2, 12, 20, (4, 5), false),
            (3, 4, 72, (3, 4), true),
            (1, 32, 128, (8, 8), true),
        ] {
            let shape = conv2d_shape(images, (ci, co), (h, w), (1, 1, 0));
            for packed in [false, true] {
                let flags = conv_case_flags(add, (false, false), packed);
                assert!(candidates(&ctx, &shape, &flags)
                    .iter()
                    .any(|c| c.kernel == kernel));
                let case = Conv2dCase::new(&ctx, &mut r, shape, flags);
                let step = case.step(&ctx).unwrap();
                assert_eq!(step.kernel, kernel);
                let mut s = cobevmoe::gpu::Schedule::new();
                s.push(step);
                s.run(&ctx).unwrap();
                case.check(&ctx, kernel);
            }
        }
        for (shape, layout) in [
            (conv2d_shape(1, (8, 8), (4, 4), (1, 1, 0)), (true, true)),
            (conv2d_shape(1, (8, 8), (3, 3), (1, 1, 0)), (false, false)),
            (conv2d_shape(1, (8, 8), (8, 8), (1, 2, 0)), (false, false)),
        ] {
            let flags = conv_case_flags(false, layout, false);
            assert!(!candidates(&ctx, &shape, &flags)
                .iter()
                .any(|c| c.kernel == kernel));
            let case = Conv2dCase::new(&ctx, &mut r, shape, flags);
            let m = case.step(&ctx).err().expect("refused").to_string();
            assert!(m.contains(kernel), "{m}");
        }
    }
}

/// Each GEMM candidate that reads f16 weights, forced in turn (the tuner may keep either):
/// the subgroup GEMM reading them as vec4<f16>, the one reading them as packed pairs from the
/// buffer and from its texel copy, at ragged shapes, held to the CPU reference; the step says
/// which kernel ran. (The texel kernels are the rule's and run in `tests/kernels.rs`.)
#[test]
fn each_f16_gemm_candidate_matches_the_reference() {
    use cobevmoe::ops::gemm::Epilogue;
    use common::kernel_cases::{gemm_case, F16_GEMM_SHAPES};
    for kernel in [
        "gemm_subgroup",
        "gemm_subgroup_packed",
        "gemm_subgroup_packed_texels",
    ] {
        let ctx = forced("gemm", kernel);
        if cobevmoe::ops::kernels::subgroup_size(&ctx).is_none() || !ctx.has_f16() {
            eprintln!("no subgroups or no SHADER_F16 here: {kernel} is not a candidate");
            continue;
        }
        for (m, k, n, seed) in F16_GEMM_SHAPES {
            let ran = gemm_case(&ctx, m, k, n, Epilogue::NONE, true, seed, false);
            assert_eq!(ran, kernel, "{m}x{k}x{n}");
        }
    }
}

/// Each attention candidate forced in turn (the tuner may keep any of its family): the subgroup
/// kernel reading qkv, the mask and the bias table from texel copies (8 or 4 queries a lane) or
/// from the buffers, the
/// GPU tier's key / value tiles through workgroup memory, a query per invocation; for windows
/// and grids, masked keys, windows as wide as a subgroup (the shuffled bias); the step says
/// which ran.
#[test]
fn each_attention_candidate_matches_the_reference() {
    use cobevmoe::ops::attention::{AttentionShape, Partition};
    use common::kernel_cases::attention_case;
    for kernel in [
        "attention_subgroup_texels_q8",
        "attention_subgroup_texels",
        "attention_subgroup",
        "attention_tiled",
        "attention",
    ] {
        let ctx = forced("attention", kernel);
        if kernel.contains("subgroup") && cobevmoe::ops::kernels::subgroup_size(&ctx).is_none() {
            eprintln!("no subgroups here: {kernel} is not a candidate");
            continue;
        }
        for (partition, (agents, side, window, dim_head), real, seed) in [
            (Partition::Window, (5, 8, 4, 8), 3, 70),
            (Partition::Grid, (5, 8, 4, 8), 5, 71),
            (Partition::Window, (3, 16, 8, 16), 2, 72),
            (Partition::Grid, (3, 16, 8, 16), 1, 73),
            // SwapFusion's head width (dim_head 32: key tiles of 32 on the tiled kernel, a
            // ragged last one at 3 x 16 keys).
            (Partition::Window, (3, 8, 4, 32), 3, 74),
            // Windows wider than the lanes (FAX's self-attention: the subgroup kernels take a
            // row's keys in blocks), an odd number of blocks a row.
            (Partition::Window, (1, 24, 24, 8), 1, 75),
            (Partition::Grid, (2, 16, 16, 8), 2, 76),
        ] {
            let shape = AttentionShape {
                agents,
                height: side,
                width: side,
                window,
                heads: 2,
                dim_head,
                partition,
            };
            let ran = attention_case(&ctx, shape, real, seed, false);
            assert_eq!(ran, kernel, "{shape:?}");
        }
    }
}

/// The packed texel GEMM on 16-row tiles (a candidate for products of more than 128 rows),
/// forced: ragged last tiles of rows and columns, a per-frame number of rows.
#[test]
fn the_16_row_packed_gemm_matches_the_reference() {
    use cobevmoe::ops::gemm::Epilogue;
    use common::kernel_cases::gemm_case;
    let kernel = "gemm_subgroup_packed_texels_r16";
    let ctx = forced("gemm", kernel);
    if cobevmoe::ops::kernels::subgroup_size(&ctx).is_none() || !ctx.has_f16() {
        eprintln!("no subgroups or no SHADER_F16 here: {kernel} is not a candidate");
        return;
    }
    for (m, k, n, seed) in [(150, 64, 136, 91), (333, 32, 8, 92), (129, 128, 72, 93)] {
        let ran = gemm_case(&ctx, m, k, n, Epilogue::NONE, true, seed, false);
        assert_eq!(ran, kernel, "{m}x{k}x{n}");
    }
}

/// The subgroup GEMMs over f32 weights and the GEMV over f16 ones, each reading B from the
/// buffer and from its texel copy, forced in turn, against the CPU reference.
#[test]
fn each_gemm_reads_b_from_the_buffer_or_its_texel_copy() {
    use cobevmoe::ops::gemm::Epilogue;
    use common::kernel_cases::gemm_case;
    let cases: [(&str, bool, (usize, usize, usize)); 4] = [
        ("gemm_subgroup", false, (150, 20, 24)),
        ("gemm_subgroup_texels", false, (37, 64, 136)),
        ("gemv_subgroup", true, (3, 64, 136)),
        ("gemv_subgroup_texels", true, (5, 32, 8)),
    ];
    for (kernel, f16, (m, k, n)) in cases {
        let ctx = forced("gemm", kernel);
        if cobevmoe::ops::kernels::subgroup_size(&ctx).is_none() || (f16 && !ctx.has_f16()) {
            eprintln!("no subgroups or no SHADER_F16 here: {kernel} is not a candidate");
            continue;
        }
        let ran = gemm_case(&ctx, m, k, n, Epilogue::NONE, f16, 90, false);
        assert_eq!(ran, kernel, "{m}x{k}x{n}");
    }
}

/// The implicit-GEMM conv2d reading its weights from the buffer (the texel twin is the rule's
/// and runs in `tests/kernels.rs`), forced, over the kernel cases of conv2d: every kernel size,
/// stride and padding, both layouts, f32 and packed f16 weights, against the CPU reference.
#[test]
fn the_implicit_gemm_conv_reads_its_weights_from_the_buffer_too() {
    let ctx = forced("conv2d", "conv2d_subgroup");
    if cobevmoe::ops::kernels::subgroup_size(&ctx).is_none() {
        eprintln!("no subgroups here: conv2d_subgroup is not a candidate");
        return;
    }
    common::kernel_cases::conv2d_cases(&ctx, Some("conv2d_subgroup"));
}

/// The portable convs, forced in turn: the GPU tier's implicit GEMM through workgroup memory
/// and the direct kernel, over the kernel cases of conv2d (every kernel size, stride and
/// padding, both layouts, f32 and packed f16 weights), against the CPU reference.
#[test]
fn each_portable_conv_matches_the_reference() {
    for kernel in ["conv2d_tiled", "conv2d"] {
        let ctx = forced("conv2d", kernel);
        common::kernel_cases::conv2d_cases(&ctx, Some(kernel));
    }
}

/// A product over a per-frame number of rows (SwapFusion's k, v projection: only the live
/// slots' keys) is measured like any other, over all its rows; the grid computed for the
/// kernel it chose then covers the rows a frame asks for, against the CPU reference.
#[test]
fn a_product_over_a_per_frame_number_of_rows_is_measured_and_its_grid_follows_the_choice() {
    use cobevmoe::ops::gemm::{gemm_ref, gemm_to_kernel, grid, Activation, Epilogue};
    use cobevmoe::ops::gemm::{GemmOutput, GemmWeight};
    let ctx = context(TuningOptions::measure(None));
    if cobevmoe::ops::kernels::subgroup_size(&ctx).is_none() {
        eprintln!("no subgroups here: the portable GEMM is the only candidate");
        return;
    }
    // More than 128 rows: the 16- and 32-row packed kernels are both candidates.
    let (m, k, n, live) = (320, 32, 16, 200);
    let mut r = rng(23);
    let a = uniform(&mut r, m * k, 1.0);
    let (bits, w_t) = uniform_f16(&mut r, n * k, 1.0);
    let weight = GemmWeight::from_torch_f16(&ctx, "w", &bits, n, k);
    let (ba, bc) = (upload(&ctx, "a", &a), zeros(&ctx, "c", m * n));
    let args = ctx.indirect_args("grid");
    let output = GemmOutput {
        columns: None,
        indirect: Some(&args),
    };
    let (step, kernel) = gemm_to_kernel(
        &ctx,
        "kv",
        &ba,
        (&weight, None),
        &bc,
        Epilogue::NONE,
        output,
    )
    .unwrap();
    let used = ctx.tuner().used();
    assert!(
        used.iter()
            .any(|(key, k, origin)| key.starts_with("gemm m 320 ")
                && k == kernel.kernel
                && *origin == Origin::Measured),
        "the per-frame product was not measured: {used:?}"
    );
    let cells = grid(&kernel, m, live, n);
    ctx.queue
        .write_buffer(&args, 0, bytemuck::cast_slice(&cells));
    let mut s = cobevmoe::gpu::Schedule::new();
    s.push(step);
    s.run(&ctx).unwrap();
    let got = ctx.read_f32(bc.buffer(), m * n).unwrap();
    let want = gemm_ref(&a, &w_t, None, m, k, n, Activation::None, None);
    assert_close(
        &format!("the first {live} rows of {m} ({})", kernel.kernel),
        &got[..live * n],
        &want[..live * n],
        1e-4,
    );
}

/// One Winograd conv `kernel` (forced on `ctx`) of `shape` with `flags` built by
/// `conv3x3_host` (the host's copy of the weights `kw` where `host`, else none), the weights
/// written after the build as a frame writes them, run once: its output.
fn winograd_run(
    ctx: &GpuContext,
    kernel: &str,
    (shape, flags): (ConvShape, ConvFlags),
    x: &[f32],
    (kw, host, bias, on): (&[f32], bool, Option<&[f32]>, bool),
) -> Vec<f32> {
    use cobevmoe::ops::conv::{candidates_with, conv3x3_host};
    assert!(candidates_with(ctx, &shape, flags, host)
        .iter()
        .any(|c| c.kernel == kernel));
    let len = shape.out_channels * shape.height * shape.width;
    let (bx, bw) = (upload(ctx, "x", x), zeros(ctx, "w", kw.len()));
    let bb = bias.map(|b| upload(ctx, "b", b));
    let enabled = upload(ctx, "enabled", &[on as u32 as f32]);
    let out = upload(ctx, "out", &vec![7.0f32; len]);
    let step = conv3x3_host(
        ctx,
        "conv",
        (shape, flags),
        &bx,
        (&bw, &enabled, bb.as_ref()),
        host.then_some(kw),
        &out,
    )
    .unwrap();
    assert_eq!(step.kernel, kernel);
    assert_eq!(
        step.dispatches(),
        if host { 3 } else { 4 },
        "(a frame's weight transform,) input transform, products, output transform"
    );
    ctx.queue
        .write_buffer(bw.buffer(), 0, bytemuck::cast_slice(kw));
    let mut s = cobevmoe::gpu::Schedule::new();
    s.push(step);
    s.run(ctx).unwrap();
    ctx.read_f32(out.buffer(), len).unwrap()
}

/// The Winograd conv3x3 candidates (`ops::winograd`: F(2x2, 3x3) and F(4x4, 3x3), the decoder's
/// and heads' convs), forced in turn on channel-first maps: sides that are not multiples of the
/// tile (ragged edge tiles), a map smaller than one tile, output channels padded to fours, bias
/// with and without ReLU, a weight set that is off (zeros); weights a frame writes (CoMoE's
/// generated kernel, transformed on the GPU) with every padding mode and the residual; held to
/// the CPU reference. An upsampled input, or static weights only on the GPU, do not list them,
/// and forcing them there is refused by name.
#[test]
fn each_winograd_conv3x3_matches_the_reference() {
    use cobevmoe::ops::conv::{candidates_with, PaddingMode};
    for kernel in ["conv3x3_winograd", "conv3x3_winograd_f4"] {
        let ctx = forced("conv3x3", kernel);
        let mut r = rng(140);
        // (in, out, height, width, relu, on)
        for (ci, co, h, w, relu, on) in [
            (8, 8, 8, 16, true, true),
            (4, 5, 7, 5, false, true),
            (12, 36, 10, 13, true, true),
            (16, 8, 3, 2, true, true),
            (8, 12, 6, 6, true, false),
        ] {
            let x = uniform(&mut r, ci * h * w, 1.0);
            let torch_w = uniform(&mut r, co * ci * 9, 0.4);
            let bias = uniform(&mut r, co, 0.5);
            let (kw, kb) = conv_weights_for_kernel(&torch_w, &bias, ci, co, false);
            let shape = ConvShape {
                sets: 1,
                in_channels: ci,
                out_channels: kb.len(),
                height: h,
                width: w,
            };
            let flags = ConvFlags {
                bias: true,
                relu,
                ..Default::default()
            };
            let got = winograd_run(&ctx, kernel, (shape, flags), &x, (&kw, true, Some(&kb), on));
            let want = if on {
                conv3x3_ref(&x, &torch_w, Some(&bias), &[1.0], ci, co, h, w, flags)
            } else {
                vec![0.0; co * h * w]
            };
            assert_close_padded(
                &format!("{kernel} {ci}->{co} at {h}x{w}"),
                &got,
                &want,
                1e-4,
            );
        }
        // Weights a frame writes (transformed on the GPU each frame: CoMoE's generated kernel),
        // every padding mode, the residual (the input added), a ragged edge.
        for (ci, h, w, padding, residual, seed) in [
            (8, 8, 8, PaddingMode::Reflect, true, 141),
            (12, 7, 10, PaddingMode::Reflect, false, 142),
            (8, 6, 9, PaddingMode::Replicate, true, 143),
            (4, 5, 6, PaddingMode::Circular, true, 144),
            (8, 9, 5, PaddingMode::Zeros, true, 145),
        ] {
            let mut r = rng(seed);
            let x = uniform(&mut r, ci * h * w, 1.0);
            let torch_w = uniform(&mut r, ci * ci * 9, 0.4);
            let (kw, _) = conv_weights_for_kernel(&torch_w, &vec![0.0; ci], ci, ci, false);
            let shape = ConvShape {
                sets: 1,
                in_channels: ci,
                out_channels: ci,
                height: h,
                width: w,
            };
            let flags = ConvFlags {
                residual,
                padding,
                per_frame_weights: true,
                ..Default::default()
            };
            let got = winograd_run(&ctx, kernel, (shape, flags), &x, (&kw, false, None, true));
            let want = conv3x3_ref(&x, &torch_w, None, &[1.0], ci, ci, h, w, flags);
            assert_close(
                &format!("{kernel} {ci}->{ci} at {h}x{w}, {padding:?}, residual {residual}, weights per frame"),
                &got,
                &want,
                1e-4,
            );
        }
        // Not candidates: an upsampled input; static weights the host does not hold.
        let (shape, _) = shape();
        let up = ConvFlags {
            upsample: true,
            ..Default::default()
        };
        assert!(!candidates_with(&ctx, &shape, up, true)
            .iter()
            .any(|c| c.kernel == kernel));
        let m = conv_on(&ctx).expect_err("refused").to_string();
        assert!(m.contains(kernel), "{m}");
    }
}

/// The portable family, forced in turn on this adapter: the GPU tier's GEMM staging 64 x 64
/// tiles through workgroup memory and the register-blocked GEMM, at ragged shapes (M, K and N
/// off their tiles, a K of one step), with f32 and f16 weights and every epilogue, and (the
/// tiled one) batches of products; against the CPU reference, the step saying which ran.
#[test]
fn each_portable_gemm_matches_the_reference() {
    use cobevmoe::ops::gemm::{Activation, Epilogue};
    use common::kernel_cases::gemm_case;
    let gelu = Epilogue {
        bias: true,
        activation: Activation::Gelu,
        ..Epilogue::NONE
    };
    let residual = Epilogue {
        bias: true,
        activation: Activation::Relu,
        accumulate: true,
        ..Epilogue::NONE
    };
    for kernel in ["gemm_tiled", "gemm"] {
        let ctx = forced("gemm", kernel);
        for (m, k, n, epilogue, f16) in [
            (150, 20, 24, Epilogue::NONE, false),
            (64, 128, 384, gelu, false),
            (70, 36, 136, residual, true),
            (1, 4, 8, Epilogue::NONE, false),
            (3, 16, 68, gelu, true),
        ] {
            if f16 && !ctx.has_f16() {
                continue;
            }
            let ran = gemm_case(&ctx, m, k, n, epilogue, f16, 91, false);
            assert_eq!(ran, kernel, "{m}x{k}x{n}");
        }
    }
    // Batches of products on the tiled kernel.
    let ctx = forced("gemm", "gemm_tiled");
    common::kernel_cases::batched_gemm_cases(
        &ctx,
        cobevmoe::ops::kernels::Candidate::portable("gemm_tiled"),
    );
}

/// Steps built as optional (the diagnostics' per-expert CoMoE path, `GpuContext::as_optional`)
/// make their pipelines but are not the frame's: a pipeline only they ask for is neither
/// remembered for the next start nor compiled ahead; the same kernel asked for by a frame's step
/// is.
#[test]
fn optional_steps_are_neither_remembered_nor_compiled_ahead() {
    let ctx = context(TuningOptions::rule());
    let (shape, flags) = shape();
    let area = shape.height * shape.width;
    let x = zeros(&ctx, "x", shape.in_channels * area);
    let weights = zeros(&ctx, "w", 9 * shape.in_channels * shape.out_channels);
    let (enabled, out) = (
        zeros(&ctx, "enabled", 1),
        zeros(&ctx, "out", shape.out_channels * area),
    );
    let build = || {
        conv3x3(
            &ctx,
            "conv",
            shape,
            flags,
            &x,
            (&weights, &enabled, None),
            &out,
        )
    };
    let optional = ctx.as_optional(build).unwrap();
    let key = ctx.pipeline_key(&optional).expect("a pipeline");
    assert!(!ctx.runs_pipeline(&key), "{key}: optional, yet a frame's");
    let framed = build().unwrap();
    assert_eq!(ctx.pipeline_key(&framed).as_deref(), Some(key.as_str()));
    assert!(
        ctx.runs_pipeline(&key),
        "{key}: a frame's step asked for it"
    );
}
