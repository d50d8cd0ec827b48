//! Where the packed subgroup GEMM's time goes on this adapter, and whether another way of
//! reading its weights pays: `gemm_subgroup_packed` as the engine runs it (B a storage
//! buffer), with B as a uniform buffer or as a `texture_2d<u32>` read by `textureLoad`
//! (lavapipe turns a storage load at a per-lane address into a loop over the lanes with a
//! branch per lane, and uniform-buffer and texel fetches into gathers without branches), with
//! its multiply-adds written as `fma()`, and, to find the A loads' share, with A's loads
//! replaced by a value computed from the index (wrong results, timing only). Variants run in
//! interleaved rounds, each result compared with the storage kernel's.
//!
//! `cargo run --release --example load_paths [-- M K N]` (default 5120 128 256: B is 64 KiB,
//! the most a uniform binding holds on lavapipe; `ROWS=16` for another register tile).

use std::time::Instant;

use cobevmoe::gpu::{AdapterChoice, Defines, GpuContext, ShaderSource};

fn main() -> anyhow::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse())
        .collect::<Result<_, _>>()?;
    let (m, k, n) = match args[..] {
        [m, k, n] => (m, k, n),
        [] => (5120, 128, 256),
        _ => anyhow::bail!("usage: load_paths [M K N]"),
    };
    let ctx = GpuContext::new(AdapterChoice::Auto)?;
    println!("{}", ctx.report());
    // The adapter's subgroup size (8 on lavapipe over AVX2, 32 or 64 on GPUs).
    let sg = cobevmoe::ops::kernels::subgroup_size(&ctx)
        .ok_or_else(|| anyhow::anyhow!("the packed GEMM needs subgroups; this adapter has none"))?;
    let rows: usize = std::env::var("ROWS").map_or(Ok(32), |r| r.parse())?;
    // Each row's four multiply-adds per vec4 as nested fma() calls.
    let fused_text: &'static str = Box::leak(
        ShaderSource::GEMM_SUBGROUP_PACKED
            .text
            .replace(
                "acc[$R][0] += av.x * b00 + av.y * b01 + av.z * b02 + av.w * b03;",
                "acc[$R][0] = fma(vec4<f32>(av.w), b03, fma(vec4<f32>(av.z), b02, fma(vec4<f32>(av.y), b01, fma(vec4<f32>(av.x), b00, acc[$R][0]))));",
            )
            .replace(
                "acc[$R][1] += av.x * b10 + av.y * b11 + av.z * b12 + av.w * b13;",
                "acc[$R][1] = fma(vec4<f32>(av.w), b13, fma(vec4<f32>(av.z), b12, fma(vec4<f32>(av.y), b11, fma(vec4<f32>(av.x), b10, acc[$R][1]))));",
            )
            .into_boxed_str(),
    );
    let specialise = |s: &ShaderSource| {
        Defines::new()
            .set("W", "u32")
            .set("ENABLE_F16", "")
            .set("PACKED", true)
            .set("SG", sg)
            .set("ROWS", rows)
            .set("PER_LANE", rows.div_ceil(sg as usize))
            .apply(s)
            .map_err(anyhow::Error::msg)
    };
    let fused = specialise(&ShaderSource {
        name: "gemm_subgroup_packed with fma",
        text: fused_text,
    })?;
    anyhow::ensure!(fused.contains("fma("), "the multiply-add lines moved");
    let base = specialise(&ShaderSource::GEMM_SUBGROUP_PACKED)?;
    let storage_decl = "@group(0) @binding(2) var<storage, read> b: array<vec4<u32>>;";
    anyhow::ensure!(base.contains(storage_decl), "the shader's B binding moved");
    let n8 = n / 8;
    let uniform = base.replace(
        storage_decl,
        &format!(
            "@group(0) @binding(2) var<uniform> b: array<vec4<u32>, {}>;",
            k * n8
        ),
    );
    let mut texture = base.replace(
        storage_decl,
        "@group(0) @binding(2) var b_tex: texture_2d<u32>;",
    );
    for (j, from) in [
        "k0 + c8",
        "k0 + n8 + c8",
        "k0 + 2u * n8 + c8",
        "k0 + 3u * n8 + c8",
    ]
    .iter()
    .enumerate()
    {
        texture = texture.replace(
            &format!("b[{from}]"),
            &format!("textureLoad(b_tex, vec2<u32>(c8, kk * 4u + {j}u), 0)"),
        );
    }

    // Data: A [m, k] f32, B [k, n / 8] packed f16 pairs, C [m, n].
    let mut seed = 1u32;
    let mut rand = || {
        seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
        (seed >> 9) as f32 / (1u32 << 23) as f32 - 0.5
    };
    let a: Vec<f32> = (0..m * k).map(|_| rand()).collect();
    let b_half: Vec<u16> = (0..k * n)
        .map(|_| half::f16::from_f32(rand()).to_bits())
        .collect();
    let a_buf = ctx.storage_from("a", &a);
    let b_buf = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("b"),
        size: (k * n * 2) as u64,
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::UNIFORM
            | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    ctx.queue
        .write_buffer(&b_buf, 0, bytemuck::cast_slice(&b_half));
    let b_tex = ctx.device.create_texture(&wgpu::TextureDescriptor {
        label: Some("b texture"),
        size: wgpu::Extent3d {
            width: n8 as u32,
            height: k as u32,
            depth_or_array_layers: 1,
        },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba32Uint,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    ctx.queue.write_texture(
        wgpu::TexelCopyTextureInfo {
            texture: &b_tex,
            mip_level: 0,
            origin: wgpu::Origin3d::ZERO,
            aspect: wgpu::TextureAspect::All,
        },
        bytemuck::cast_slice(&b_half),
        wgpu::TexelCopyBufferLayout {
            offset: 0,
            bytes_per_row: Some((n8 * 16) as u32),
            rows_per_image: Some(k as u32),
        },
        wgpu::Extent3d {
            width: n8 as u32,
            height: k as u32,
            depth_or_array_layers: 1,
        },
    );
    let b_view = b_tex.create_view(&Default::default());
    let bias = ctx.storage("bias", (n * 4) as u64);
    let params: [u32; 8] = [m as u32, n as u32, k as u32, 0, (n / 4) as u32, 0, 0, 0];
    let p_buf = ctx.uniform("params", &params);
    let grid = [
        (n / 4).div_ceil(2 * sg as usize) as u32,
        m.div_ceil(rows) as u32,
        1,
    ];

    // A's loads replaced by the index as a value (A still bound: one read in the epilogue).
    let no_a = |t: &str| {
        format!(
            "{}\nfn fake_a(i: u32) -> vec4<f32> {{ return vec4<f32>(f32(i)); }}\n",
            t.replace("= a[my_rows[", "= fake_a(my_rows[")
                .replace("+ kk];", "+ kk);")
                .replace(
                    "let bias0 = bias_of(cl0);",
                    "let bias0 = bias_of(cl0) + a[0] * 0.0;"
                )
        )
    };
    let (storage_no_a, texture_no_a) = (no_a(&base), no_a(&texture));
    let mut outputs = Vec::new();
    let mut built = Vec::new();
    for (name, text) in [
        ("storage", &base),
        ("storage fma", &fused),
        ("uniform", &uniform),
        ("texture", &texture),
        ("storage no A", &storage_no_a),
        ("texture no A", &texture_no_a),
    ] {
        let c_buf = ctx.storage("c", (m * n * 4) as u64);
        let module = ctx
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(name),
                source: wgpu::ShaderSource::Wgsl(text.as_str().into()),
            });
        let pipeline = ctx
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(name),
                layout: None,
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: None,
            });
        let b_resource = if name.starts_with("texture") {
            wgpu::BindingResource::TextureView(&b_view)
        } else {
            b_buf.as_entire_binding()
        };
        let group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(name),
            layout: &pipeline.get_bind_group_layout(0),
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: p_buf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: a_buf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: b_resource,
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: bias.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: c_buf.as_entire_binding(),
                },
            ],
        });
        built.push((name, pipeline, group, c_buf));
    }
    // `times` dispatches in one submission, ms each.
    let run = |(name, pipeline, group, _): &(
        &str,
        wgpu::ComputePipeline,
        wgpu::BindGroup,
        wgpu::Buffer,
    ),
               times: u32|
     -> anyhow::Result<f64> {
        let t = Instant::now();
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, group, &[]);
            for _ in 0..times {
                pass.dispatch_workgroups(grid[0], grid[1], grid[2]);
            }
        }
        ctx.submit_and_wait(name, encoder)?;
        Ok(t.elapsed().as_secs_f64() * 1e3 / times as f64)
    };
    // lavapipe compiles at the first dispatch.
    let compiled: Vec<f64> = built.iter().map(|b| run(b, 1)).collect::<Result<_, _>>()?;
    const ROUNDS: usize = 9;
    let mut times = vec![Vec::new(); built.len()];
    for _ in 0..ROUNDS {
        for (i, b) in built.iter().enumerate() {
            times[i].push(run(b, 3)?);
        }
    }
    for (i, (name, _, _, c_buf)) in built.iter().enumerate() {
        let mut ms = times[i].clone();
        ms.sort_by(f64::total_cmp);
        let med = ms[ROUNDS / 2];
        let gflops = 2.0 * (m * k * n) as f64 / (med * 1e6);
        println!(
            "{name:13} {med:8.2} ms a product (median of {ROUNDS} interleaved rounds of 3; min {:.2}, max {:.2}), {gflops:5.1} GFLOP/s; first dispatch (compile) {:.0} ms",
            ms[0],
            ms[ROUNDS - 1],
            compiled[i]
        );
        outputs.push(ctx.read_f32(c_buf, m * n)?);
    }
    for (i, name) in ["storage fma", "uniform", "texture"].iter().enumerate() {
        let diff = outputs[0]
            .iter()
            .zip(&outputs[i + 1])
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        println!("{name} against storage: max |diff| {diff:e}");
    }
    Ok(())
}
