//! How long a kernel takes to compile: the first dispatch of one WGSL file (lavapipe compiles a
//! pipeline there), for finding which code makes LLVM slow.
//!
//! `cargo run --release --example compile_time -- emit gemm_subgroup W=f32 ENABLE_F16= SG=8 ROWS=32 PER_LANE=4 > g.wgsl`
//! writes a shader specialised as the engine would; edit it, then
//! `MESA_SHADER_CACHE_DISABLE=true cargo run --release --example compile_time -- g.wgsl`
//! times pipeline creation and two dispatches of one workgroup (every binding a zeroed buffer,
//! the params' first fields small, so loops run a few steps: the compile does not depend on data).
//! `CHECKS=none|nodiv|noloop|nobounds` turns naga's run-time checks off (all or one), `ZERO_INIT=0`
//! the zeroing of workgroup memory, for seeing what they cost.
//!
//! Texel-copy bindings (`texture_2d`, `texture_storage_2d`) get a 4096 x 256 texture each.
//!
//! `compile_time ab A.wgsl B.wgsl --params 5,32,32,8,4,128,0,f0.17677,4 --grid 16,4,16 [--grid-b X,Y,Z] [--params-b LIST] [--rounds 15]`
//! times two variants of one kernel (same bindings) dispatched alternately in one process, every
//! storage buffer 32 MiB of 1.0f32 and the params as given (`fX` an f32): on a shared, noisy host
//! only an interleaved run tells a 10 % change. Prints each one's minimum and median in ms.
//!
//! `compile_time front CHOICES.json` times naga's WGSL front end on every pipeline a kernel-choice
//! file remembers (each is parsed by wgpu once per device that makes it): its time grows with
//! the square of a function's expressions, so unrolled text in one function is what to look for.

use std::time::Instant;

use cobevmoe::gpu::{
    shader_binding_kinds, shader_bindings, AdapterChoice, Defines, GpuContext, ShaderSource as S,
};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("emit") if args.len() >= 2 => {
            let source = S::by_name(&args[1])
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
        Some("ab") if args.len() >= 3 => ab(&args[1..]),
        Some("front") if args.len() == 2 => front(&args[1]),
        Some(path) => time(path),
        None => anyhow::bail!(
            "usage: compile_time FILE.wgsl | emit NAME [NAME=VALUE ...] | ab A.wgsl B.wgsl --params LIST --grid X,Y,Z [--rounds N] | front CHOICES.json"
        ),
    }
}

/// One kernel's pipeline, with naga's checks and workgroup zeroing as the environment asks.
fn pipeline(ctx: &GpuContext, text: &str) -> wgpu::ComputePipeline {
    let mut checks = wgpu::ShaderRuntimeChecks::checked();
    match std::env::var("CHECKS").as_deref() {
        Ok("none") => checks = wgpu::ShaderRuntimeChecks::unchecked(),
        Ok("nodiv") => checks.int_div_checks = false,
        Ok("noloop") => checks.force_loop_bounding = false,
        Ok("nobounds") => checks.bounds_checks = false,
        _ => {}
    }
    let zero_init = std::env::var("ZERO_INIT").as_deref() != Ok("0");
    let desc = wgpu::ShaderModuleDescriptor {
        label: None,
        source: wgpu::ShaderSource::Wgsl(text.into()),
    };
    // SAFETY: a measurement tool, run on the engine's own kernels.
    let module = unsafe { ctx.device.create_shader_module_trusted(desc, checks) };
    ctx.device
        .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: None,
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: wgpu::PipelineCompilationOptions {
                zero_initialize_workgroup_memory: zero_init,
                ..Default::default()
            },
            cache: None,
        })
}

/// A bind group of `text`'s bindings: the uniform holds `params`, every storage buffer
/// `storage_bytes` filled with `fill`.
fn bind(
    ctx: &GpuContext,
    text: &str,
    pipeline: &wgpu::ComputePipeline,
    params: &[u32; 64],
    storage_bytes: u64,
    fill: f32,
) -> wgpu::BindGroup {
    // Texel copies: a 4096 x 256 texture each, every texel `fill` (f32) or two f16 ones (u32).
    let views: Vec<(u32, wgpu::TextureView)> = shader_binding_kinds(text)
        .into_iter()
        .filter_map(|(binding, _, kind)| {
            let t =
                kind.placeholder_texture(&ctx.device, (4096, 256), wgpu::TextureUsages::COPY_DST)?;
            let format = t.format();
            let per = format.block_copy_size(None).unwrap_or(16) / 4;
            let word = match format {
                wgpu::TextureFormat::Rgba32Uint => 0x3c00_3c00u32,
                _ => fill.to_bits(),
            };
            let words = vec![word; 4096 * 256 * per as usize];
            ctx.queue.write_texture(
                t.as_image_copy(),
                bytemuck::cast_slice(&words),
                wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(4096 * 4 * per),
                    rows_per_image: Some(256),
                },
                t.size(),
            );
            Some((binding, t.create_view(&Default::default())))
        })
        .collect();
    let buffers: Vec<(u32, wgpu::Buffer)> = shader_bindings(text)
        .into_iter()
        .filter(|(binding, _)| views.iter().all(|(v, _)| v != binding))
        .map(|(binding, _)| {
            let uniform = text.contains(&format!("@binding({binding}) var<uniform>"));
            // The params at binding 0; any other uniform binding is a 64 KiB table of `fill`.
            let buffer = if uniform && binding == 0 {
                ctx.uniform("params", params)
            } else if uniform {
                ctx.uniform("table", &[fill; 16384])
            } else {
                let b = ctx.storage("data", storage_bytes);
                let words = vec![fill; (storage_bytes / 4) as usize];
                ctx.queue.write_buffer(&b, 0, bytemuck::cast_slice(&words));
                b
            };
            (binding, buffer)
        })
        .collect();
    let mut entries: Vec<_> = buffers
        .iter()
        .map(|(binding, b)| wgpu::BindGroupEntry {
            binding: *binding,
            resource: b.as_entire_binding(),
        })
        .collect();
    entries.extend(views.iter().map(|(binding, v)| wgpu::BindGroupEntry {
        binding: *binding,
        resource: wgpu::BindingResource::TextureView(v),
    }));
    ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &pipeline.get_bind_group_layout(0),
        entries: &entries,
    })
}

/// Wall time of one dispatch of `grid` workgroups, waited for.
fn dispatch(
    ctx: &GpuContext,
    pipeline: &wgpu::ComputePipeline,
    group: &wgpu::BindGroup,
    grid: [u32; 3],
) -> anyhow::Result<std::time::Duration> {
    let t = Instant::now();
    let mut encoder = ctx.device.create_command_encoder(&Default::default());
    {
        let mut pass = encoder.begin_compute_pass(&Default::default());
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, group, &[]);
        pass.dispatch_workgroups(grid[0], grid[1], grid[2]);
    }
    ctx.submit_and_wait("dispatch", encoder)?;
    Ok(t.elapsed())
}

/// naga's parse of each pipeline a choice file lists, slowest first.
fn front(path: &str) -> anyhow::Result<()> {
    let file: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path)?)?;
    let list = file["pipelines"]
        .as_array()
        .ok_or_else(|| anyhow::anyhow!("{path} lists no pipelines"))?;
    let mut rows = Vec::new();
    for record in list {
        let name = record["shader"].as_str().unwrap_or_default();
        let Some(source) = S::by_name(name) else {
            continue;
        };
        let mut defines = Defines::new();
        if let Some(values) = record["defines"].as_object() {
            for (k, v) in values {
                defines = defines.set(k, v.as_str().unwrap_or_default());
            }
        }
        let text = defines.apply(source).map_err(anyhow::Error::msg)?;
        let started = Instant::now();
        let module = wgpu::naga::front::wgsl::parse_str(&text)
            .map_err(|e| anyhow::anyhow!("{name}: {}", e.emit_to_string(&text)))?;
        let ms = started.elapsed().as_secs_f64() * 1e3;
        let largest = module
            .functions
            .iter()
            .map(|(_, f)| f.expressions.len())
            .chain(
                module
                    .entry_points
                    .iter()
                    .map(|e| e.function.expressions.len()),
            )
            .max()
            .unwrap_or(0);
        rows.push((ms, largest, text.lines().count(), name.to_string()));
    }
    rows.sort_by(|a, b| b.0.total_cmp(&a.0));
    let total: f64 = rows.iter().map(|r| r.0).sum();
    println!(
        "{:>9} {:>22} {:>6}  shader",
        "parse ms", "largest function exprs", "lines"
    );
    for (ms, largest, lines, name) in rows {
        println!("{ms:9.2} {largest:22} {lines:6}  {name}");
    }
    println!("{total:9.2} in all");
    Ok(())
}

fn time(path: &str) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(path)?;
    let ctx = GpuContext::new(AdapterChoice::Auto)?;
    let t = Instant::now();
    let pipeline = pipeline(&ctx, &text);
    let created = t.elapsed();
    // sizes 8 and 2 in the first fields, zero flags after them
    let mut params = [0u32; 64];
    params[..6].copy_from_slice(&[8, 8, 8, 2, 2, 2]);
    let group = bind(&ctx, &text, &pipeline, &params, 1 << 22, 0.0);
    for round in 0..2 {
        let took = dispatch(&ctx, &pipeline, &group, [1, 1, 1])?;
        println!(
            "{path}: created in {created:.2?}, dispatch {round} (compile included on the first) {took:.2?}"
        );
    }
    Ok(())
}

fn ab(args: &[String]) -> anyhow::Result<()> {
    let value = |flag: &str| -> anyhow::Result<Option<&str>> {
        match args.iter().position(|a| a == flag) {
            Some(i) => Ok(Some(
                args.get(i + 1)
                    .ok_or_else(|| anyhow::anyhow!("{flag} needs a value"))?
                    .as_str(),
            )),
            None => Ok(None),
        }
    };
    let parse_params = |text: Option<&str>| -> anyhow::Result<[u32; 64]> {
        let mut params = [0u32; 64];
        for (i, v) in text
            .unwrap_or("")
            .split(',')
            .filter(|v| !v.is_empty())
            .enumerate()
        {
            params[i] = match v.strip_prefix('f') {
                Some(f) => f.parse::<f32>()?.to_bits(),
                None => v.parse()?,
            };
        }
        Ok(params)
    };
    let params_a = parse_params(value("--params")?)?;
    // `--params-b`: B's own parameters (the same kernel with another flag, say).
    let params_b = match value("--params-b")? {
        Some(text) => parse_params(Some(text))?,
        None => params_a,
    };
    let parse_grid = |flag: &str, text: Option<&str>| -> anyhow::Result<[u32; 3]> {
        let grid: Vec<u32> = text
            .ok_or_else(|| anyhow::anyhow!("{flag} X,Y,Z is needed"))?
            .split(',')
            .map(str::parse)
            .collect::<Result<_, _>>()?;
        anyhow::ensure!(grid.len() == 3, "{flag} takes X,Y,Z");
        Ok([grid[0], grid[1], grid[2]])
    };
    let grid_a = parse_grid("--grid", value("--grid")?)?;
    // `--grid-b`: B's own grid, for variants that tile the same work differently.
    let grid_b = match value("--grid-b")? {
        Some(text) => parse_grid("--grid-b", Some(text))?,
        None => grid_a,
    };
    let rounds: usize = value("--rounds")?.map_or(Ok(15), str::parse)?;
    let ctx = GpuContext::new(AdapterChoice::Auto)?;
    let kernels: Vec<_> = args[..2]
        .iter()
        .zip([(grid_a, params_a), (grid_b, params_b)])
        .map(|(path, (grid, params))| -> anyhow::Result<_> {
            let text = std::fs::read_to_string(path)?;
            let p = pipeline(&ctx, &text);
            let g = bind(&ctx, &text, &p, &params, 32 << 20, 1.0);
            dispatch(&ctx, &p, &g, grid)?; // compile
            Ok((path, p, g, grid, Vec::new()))
        })
        .collect::<Result<_, _>>()?;
    let mut kernels = kernels;
    for _ in 0..rounds {
        for (_, p, g, grid, times) in &mut kernels {
            times.push(dispatch(&ctx, p, g, *grid)?.as_secs_f64() * 1e3);
        }
    }
    for (path, _, _, _, times) in &mut kernels {
        times.sort_by(f64::total_cmp);
        println!(
            "{path}: min {:.3} ms, median {:.3} ms ({rounds} rounds, interleaved)",
            times[0],
            times[times.len() / 2]
        );
    }
    Ok(())
}
