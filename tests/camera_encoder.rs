//! The camera encoder's stages on the GPU: ResNet34 layer by layer against its CPU reference
//! (random input) and against the PyTorch reference's trace of a golden camera scene (the image
//! preparation included). The whole encoder and frame: `tests/camera_golden.rs`.

mod common;

use cobevmoe::gpu::Schedule;
use cobevmoe::model::encoder::resnet::{ResnetGpu, ResnetWeights};
use cobevmoe::ops::conv2d::{from_blocked, to_blocked};
use cobevmoe::ops::image::{image_prep, pack_bytes};
use cobevmoe::Scene;
use common::{assert_close, ctx, expected, golden, rng, tensor_f32, uniform};

fn tiny_camera() -> ResnetWeights {
    ResnetWeights::load(&common::tiny_camera_weights()).unwrap()
}

fn largest(v: &[f32]) -> f32 {
    v.iter().fold(0.0f32, |m, x| m.max(x.abs()))
}

#[test]
fn resnet34_matches_its_cpu_reference_layer_by_layer() {
    let ctx = ctx();
    let (images, hw) = (2, (64, 96));
    let resnet = tiny_camera();
    let mut r = rng(4);
    // A normalised input: three channels of unit scale, the fourth zero.
    let area = hw.0 * hw.1;
    let mut x = uniform(&mut r, images * 4 * area, 1.5);
    for n in 0..images {
        x[(n * 4 + 3) * area..(n * 4 + 4) * area].fill(0.0);
    }
    let gpu = ResnetGpu::new(&ctx, &resnet, images, hw).unwrap();
    // The GPU side takes and gives channel-blocked maps.
    let blocked = to_blocked(&x, images, 4, area);
    ctx.queue
        .write_buffer(gpu.input.buffer(), 0, bytemuck::cast_slice(&blocked));
    gpu.schedule.run(&ctx).unwrap();
    let want = resnet.reference(&x, images, hw);
    let sizes = ResnetWeights::layer_sizes(hw);
    for (k, (t, want)) in gpu.features.iter().zip(&want).enumerate() {
        let [_, c, h, w] = t.shape() else {
            panic!("a map [images, C, h, w]")
        };
        assert_eq!((*h, *w), sizes[resnet.id_pick[k]], "layer size");
        let area = h * w;
        let got = from_blocked(
            &ctx.read_f32(t.buffer(), images * c * area).unwrap(),
            images,
            *c,
            area,
        );
        let scale = largest(want);
        assert!(scale > 0.1, "a layer of non-trivial values ({scale})");
        assert_close(
            &format!("resnet layer{}", resnet.id_pick[k] + 1),
            &got,
            want,
            1e-5 * scale,
        );
    }
}

#[test]
fn image_preparation_and_resnet_match_the_pytorch_trace() {
    let ctx = ctx();
    let case = "tiny_camera_agents_1";
    let scene = Scene::open(golden(&format!("{case}.scene.bin"))).unwrap();
    let cams = scene.cameras.as_ref().unwrap();
    let [_, m, h, w] = cams.shape;
    let resnet = tiny_camera();
    let gpu = ResnetGpu::new(&ctx, &resnet, m, (h, w)).unwrap();
    let words = pack_bytes(&cams.images[..m * h * w * 3]);
    let src = ctx.tensor_from("images", &[words.len()], &words);
    let mut s = Schedule::new();
    s.push(image_prep(&ctx, "prep", (m, (h, w)), (h, w), &src, &gpu.input).unwrap());
    s.run(&ctx).unwrap();
    gpu.schedule.run(&ctx).unwrap();
    let e = expected(case);
    // The prepared input: the reference's three channels, the kernel's zero fourth.
    let input = from_blocked(
        &ctx.read_f32(gpu.input.buffer(), m * 4 * h * w).unwrap(),
        m,
        4,
        h * w,
    );
    let want = tensor_f32(&e, "trace.input");
    for n in 0..m {
        let got = &input[n * 4 * h * w..(n * 4 + 3) * h * w];
        assert_close(
            "prepared images",
            got,
            &want[n * 3 * h * w..(n + 1) * 3 * h * w],
            2e-6,
        );
    }
    for (k, t) in gpu.features.iter().enumerate() {
        let name = format!("trace.resnet.layer{}", resnet.id_pick[k] + 1);
        let want = tensor_f32(&e, &name);
        let c = t.shape()[1];
        let area = t.shape()[2] * t.shape()[3];
        let got = from_blocked(&ctx.read_f32(t.buffer(), m * c * area).unwrap(), m, c, area);
        assert_close(&name, &got, &want, 1e-5 * largest(&want));
    }
}
