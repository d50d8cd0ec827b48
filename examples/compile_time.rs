//! How long a kernel takes to compile: the first dispatch of one WGSL file (lavapipe compiles a
//! pipeline there), for finding which code makes LLVM slow.
//!
//! `cargo run --release --example compile_time -- emit gemm_subgroup W=f32 ENABLE_F16= SG=8 ROWS=32 PER_LANE=4 > g.wgsl`
//! writes a shader specialised as the engine would; edit it, then
//! `MESA_SHADER_CACHE_DISABLE=true cargo run --release --example compile_time -- g.wgsl`
//! times pipeline creation and two dispatches of one workgroup (every binding a zeroed buffer,
//! the params' first fields small, so loops run a few steps: the compile does not depend on data).

use std::time::Instant;

use cobevmoe::gpu::{shader_bindings, AdapterChoice, Defines, GpuContext, ShaderSource as S};

const SOURCES: &[S] = &[
    S::LAYER_NORM,
    S::GEMM,
    S::GEMM_SUBGROUP,
    S::GEMM_SUBGROUP_PACKED,
    S::ATTENTION,
    S::ATTENTION_SUBGROUP,
    S::CONV3X3,
    S::CONV3X3_SUBGROUP,
    S::CONV3X3_ROWS,
    S::LAYER_NORM_SUBGROUP,
    S::GEMV_SUBGROUP,
    S::CONV2D,
    S::CONV2D_SUBGROUP,
    S::CROSS_ATTENTION,
    S::CROSS_ATTENTION_SUBGROUP,
    S::CAMERA_EMBED,
    S::MAX_POOL,
    S::IMAGE_PREP,
];

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("emit") if args.len() >= 2 => {
            let source = SOURCES
                .iter()
                .find(|s| s.name == args[1])
                .ok_or_else(|| anyhow::anyhow!("no shader named {}", args[1]))?;
            let mut defines = Defines::new();
            for kv in &args[2..] {
                let (k, v) = kv
                    .split_once('=')
                    .ok_or_else(|| anyhow::anyhow!("'{kv}' is not NAME=VALUE"))?;
                defines = defines.set(k, v);
            }
            print!("{}", defines.apply(source).map_err(anyhow::Error::msg)?);
            Ok(())
        }
        Some(path) => time(path),
        None => anyhow::bail!("usage: compile_time FILE.wgsl | emit NAME [NAME=VALUE ...]"),
    }
}

fn time(path: &str) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path)?;
    let ctx = GpuContext::new(AdapterChoice::Auto)?;
    let device = &ctx.device;
    let t = Instant::now();
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: None,
        source: wgpu::ShaderSource::Wgsl(text.as_str().into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: None,
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    });
    let created = t.elapsed();
    let buffers: Vec<(u32, wgpu::Buffer)> = shader_bindings(&text)
        .into_iter()
        .map(|(binding, _)| {
            let uniform = text.contains(&format!("@binding({binding}) var<uniform>"));
            let buffer = if uniform {
                // sizes 8 and 2 in the first fields, zero flags after them
                let mut params = [0u32; 64];
                params[..6].copy_from_slice(&[8, 8, 8, 2, 2, 2]);
                ctx.uniform("params", &params)
            } else {
                ctx.storage("data", 1 << 22)
            };
            (binding, buffer)
        })
        .collect();
    let entries: Vec<_> = buffers
        .iter()
        .map(|(binding, b)| wgpu::BindGroupEntry {
            binding: *binding,
            resource: b.as_entire_binding(),
        })
        .collect();
    let group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &pipeline.get_bind_group_layout(0),
        entries: &entries,
    });
    for round in 0..2 {
        let t = Instant::now();
        let mut encoder = device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &group, &[]);
            pass.dispatch_workgroups(1, 1, 1);
        }
        ctx.submit_and_wait("dispatch", encoder)?;
        println!(
            "{path}: created in {created:.2?}, dispatch {round} (compile included on the first) {:.2?}",
            t.elapsed()
        );
    }
    Ok(())
}
