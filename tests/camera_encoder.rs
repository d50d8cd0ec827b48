//! The camera encoder on the GPU against its CPU reference (random weights and images, small
//! sizes): the image preparation, ResNet34's layers. The goldens from the PyTorch reference are
//! in `tests/camera_golden.rs`.

mod common;

use cobevmoe::model::encoder::resnet::{ResnetGpu, ResnetWeights, BLOCKS, CHANNELS};
use cobevmoe::model::{EncoderConfig, Weights};
use common::{assert_close, config, ctx, random_model_with, rng, uniform, Storage};
use rand::Rng;

/// Random ResNet34 tensors under torchvision's names: convs of PyTorch-like scale, BatchNorms
/// with non-trivial statistics (positive variances).
fn resnet_tensors(seed: u64) -> Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> {
    let mut r = rng(seed);
    let mut out = Vec::new();
    let mut push = |name: String, shape: Vec<usize>, data: Vec<f32>| {
        out.push((
            name,
            safetensors::Dtype::F32,
            shape,
            bytemuck::cast_slice(&data).to_vec(),
        ));
    };
    let mut conv_bn = |r: &mut rand::rngs::SmallRng,
                       conv: String,
                       bn: String,
                       cin: usize,
                       cout: usize,
                       k: usize| {
        let scale = (2.0 / (cin * k * k) as f32).sqrt();
        push(
            format!("{conv}.weight"),
            vec![cout, cin, k, k],
            uniform(r, cout * cin * k * k, scale),
        );
        push(
            format!("{bn}.weight"),
            vec![cout],
            (0..cout).map(|_| r.random_range(0.5..1.5)).collect(),
        );
        push(format!("{bn}.bias"), vec![cout], uniform(r, cout, 0.2));
        push(
            format!("{bn}.running_mean"),
            vec![cout],
            uniform(r, cout, 0.2),
        );
        push(
            format!("{bn}.running_var"),
            vec![cout],
            (0..cout).map(|_| r.random_range(0.5..1.5)).collect(),
        );
    };
    let p = "encoder.encoder";
    conv_bn(&mut r, format!("{p}.conv1"), format!("{p}.bn1"), 3, 64, 7);
    let mut cin = 64;
    for (l, (&blocks, &c)) in BLOCKS.iter().zip(&CHANNELS).enumerate() {
        for b in 0..blocks {
            let key = format!("{p}.layer{}.{b}", l + 1);
            let block_in = if b == 0 { cin } else { c };
            conv_bn(
                &mut r,
                format!("{key}.conv1"),
                format!("{key}.bn1"),
                block_in,
                c,
                3,
            );
            conv_bn(
                &mut r,
                format!("{key}.conv2"),
                format!("{key}.bn2"),
                c,
                c,
                3,
            );
            if b == 0 && l > 0 {
                conv_bn(
                    &mut r,
                    format!("{key}.downsample.0"),
                    format!("{key}.downsample.1"),
                    block_in,
                    c,
                    1,
                );
            }
        }
        cin = c;
    }
    out
}

fn camera_model(image: usize, seed: u64) -> Weights {
    let mut cfg = config(16, 8, 2, 1, 4, 8, 32);
    cfg.encoder = Some(EncoderConfig {
        num_layers: 34,
        image_height: image,
        image_width: image,
        id_pick: vec![1, 2, 3],
        pretrained: false,
    });
    let bytes = random_model_with(&cfg, seed, Storage::F32, |t| {
        t.extend(resnet_tensors(seed + 7))
    });
    Weights::from_bytes(&bytes).unwrap()
}

#[test]
fn resnet34_matches_its_reference_layer_by_layer() {
    let ctx = ctx();
    let (images, hw) = (2, (64, 96));
    let weights = camera_model(64, 3);
    let resnet = ResnetWeights::load(&weights).unwrap();
    let mut r = rng(4);
    // A normalised input: three channels of unit scale, the fourth zero.
    let mut x = uniform(&mut r, images * 4 * hw.0 * hw.1, 1.5);
    for n in 0..images {
        let area = hw.0 * hw.1;
        x[(n * 4 + 3) * area..(n * 4 + 4) * area].fill(0.0);
    }
    let gpu = ResnetGpu::new(&ctx, &resnet, images, hw).unwrap();
    ctx.queue
        .write_buffer(&gpu.input, 0, bytemuck::cast_slice(&x));
    gpu.schedule.run(&ctx).unwrap();
    let want = resnet.reference(&x, images, hw);
    let sizes = ResnetWeights::layer_sizes(hw);
    for (k, ((buf, c, size), want)) in gpu.features.iter().zip(&want).enumerate() {
        assert_eq!(*size, sizes[resnet.id_pick[k]], "layer size");
        let got = ctx.read_f32(buf, images * c * size.0 * size.1).unwrap();
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(scale > 0.1, "a layer of non-trivial values ({scale})");
        assert_close(
            &format!("resnet layer{}", resnet.id_pick[k] + 1),
            &got,
            want,
            1e-4 * scale.max(1.0),
        );
    }
}
