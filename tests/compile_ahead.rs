//! Compiling an engine's pipelines ahead on helper devices (`gpu::compile_ahead`): the helper
//! compiles every pipeline of the frame into Mesa's shader cache, and another device's helper
//! finds them there and stops at once; a measuring context's helper compiles the candidates
//! the tuner times. One test in its own process: it points Mesa at an empty
//! cache folder before any device opens.

mod common;

use std::sync::Arc;
use std::time::{Duration, Instant};

use cobevmoe::gpu::{ContextOptions, TuningOptions};
use cobevmoe::model::Weights;
use cobevmoe::{Engine, GpuContext};
use common::{assert_close, config, random_model, rng, uniform, Storage};

fn context(helpers: usize) -> Arc<GpuContext> {
    context_tuned(helpers, TuningOptions::rule())
}

fn context_tuned(helpers: usize, tuning: TuningOptions) -> Arc<GpuContext> {
    Arc::new(
        GpuContext::with_options(ContextOptions {
            tuning: Some(tuning),
            compile_helpers: Some(helpers),
            ..Default::default()
        })
        .expect("a GPU adapter (install mesa-vulkan-drivers)"),
    )
}

/// The helpers' report once every helper has stopped.
fn finished(ctx: &GpuContext) -> cobevmoe::gpu::compile_ahead::Report {
    let started = Instant::now();
    loop {
        let r = ctx.compiled_ahead();
        if r.running == 0 {
            return r;
        }
        assert!(
            started.elapsed() < Duration::from_secs(600),
            "helpers still running: {r:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// The bytes of the files under `dir` (Mesa's cache grows by what is compiled into it).
fn bytes_under(dir: &std::path::Path) -> u64 {
    std::fs::read_dir(dir).map_or(0, |entries| {
        entries
            .flatten()
            .map(|e| match e.file_type() {
                Ok(t) if t.is_dir() => bytes_under(&e.path()),
                _ => e.metadata().map_or(0, |m| m.len()),
            })
            .sum()
    })
}

#[test]
fn helpers_fill_the_shader_cache_and_stop_where_it_is_warm() {
    let dir = std::env::temp_dir().join(format!("cobevmoe-test-mesa-cache-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // SAFETY: the only test of this binary, before any device (or other thread) exists.
    unsafe {
        std::env::set_var("MESA_SHADER_CACHE_DIR", &dir);
        std::env::remove_var("MESA_SHADER_CACHE_DISABLE");
    }
    let first = context(1);
    if !first.adapter_description().contains("llvmpipe") {
        eprintln!("not lavapipe: a GPU's driver compiles when a pipeline is made; nothing to do");
        return;
    }
    let cfg = config(32, 16, 3, 1, 4, 32, 64);
    let weights = Weights::from_bytes(&random_model(&cfg, 900, Storage::F32)).unwrap();
    let mut engine = Engine::new(first.clone(), &weights).unwrap();
    // No frame has run: the build has waited for the helper, which took every pipeline the
    // engine made but those the build dispatched itself (the copies of static weights into
    // their texel copies) and compiled them: the frame below finds them all.
    let report = first.compiled_ahead();
    assert_eq!(report.running, 0, "the build did not wait for its helper");
    let at_build = first.pipelines_recorded();
    assert_eq!(
        report.dispatched,
        first.pipelines_asked() - at_build,
        "the helper took {report:?} of {} pipelines ({at_build} dispatched by the build)",
        first.pipelines_asked()
    );
    assert!(report.compiled > 0, "{report:?}");
    // Their compile times are kept for the next cold start's order.
    let costs = first.tuner().compile_costs();
    assert_eq!(costs.len(), report.compiled, "{costs:?}");
    assert!(costs.values().all(|&ms| ms >= 20.0), "{costs:?}");
    // A second device: its helper's first two pipelines are in the cache, so it stops there.
    let second = context(1);
    let mut again = Engine::new(second.clone(), &weights).unwrap();
    let warm = finished(&second);
    assert_eq!(
        (warm.compiled, warm.dispatched),
        (0, 2),
        "the cache the first helper filled was not found"
    );
    // The frames are what they are without helpers.
    let plain = context(0);
    let mut without = Engine::new(plain.clone(), &weights).unwrap();
    assert_eq!(plain.compiled_ahead().compiled, 0);
    let mut r = rng(901);
    let x = uniform(&mut r, 3 * 32 * 256, 1.0);
    let mask = common::agent_mask(&mut r, 3, 256, 3);
    // The frame's device finds what the helper compiled. Where their cache keys differ, the
    // frame compiles and stores its own: measured, 1.9 KB added (the driver's bookkeeping)
    // with every key the same, 31 KB where the helper compiled the kernels with workgroup
    // memory without its zeroing; the helper's eleven are 1.5 MB.
    let filled = bytes_under(&dir);
    let got = engine.fuse(&x, &mask).unwrap();
    let added = bytes_under(&dir) - filled;
    assert!(
        added < 8 << 10,
        "the frame compiled its own: the cache grew by {added} bytes past the helper's {filled}"
    );
    let want = without.fuse(&x, &mask).unwrap();
    assert_eq!(got, want);
    assert_eq!(again.fuse(&x, &mask).unwrap(), want);
    // Measuring: the candidates past each op's first, which the rule's engines never ran,
    // compile on the helper while the first compiles here.
    let tuned = context_tuned(1, TuningOptions::measure(None));
    let mut measured = Engine::new(tuned.clone(), &weights).unwrap();
    assert!(tuned.tuner().measured() > 0, "nothing was measured");
    let helped = tuned.compiled_ahead().compiled;
    assert!(helped > 0, "the helper compiled no candidate");
    assert_close(
        "measured engine",
        &measured.fuse(&x, &mask).unwrap(),
        &want,
        1e-4,
    );
    // A start that remembers the last run's pipelines gives them to its helpers while it
    // reads the weights, and gives none out twice: a measuring context with a choice folder
    // writes the list, the next start (a cold cache again) compiles it.
    let choices = dir.join("choices");
    let writer = context_tuned(1, TuningOptions::measure(Some(choices.clone())));
    drop(Engine::new(writer.clone(), &weights).unwrap());
    let cold = dir.join("second-cache");
    // SAFETY: no other thread reads the environment now (every helper above was waited for).
    unsafe { std::env::set_var("MESA_SHADER_CACHE_DIR", &cold) };
    let next = context_tuned(1, TuningOptions::measure(Some(choices)));
    drop(Engine::new(next.clone(), &weights).unwrap());
    let r = next.compiled_ahead();
    assert_eq!(next.tuner().measured(), 0);
    assert_eq!(
        (r.remembered, r.dispatched),
        (next.pipelines_asked(), next.pipelines_asked()),
        "{r:?}"
    );
    // Every one compiled by a helper, but where the build's own copies of static weights (the
    // pipelines it dispatched) compiled first and the helper found them in the cache.
    let at_build = next.pipelines_recorded();
    assert!(
        r.compiled + at_build >= r.dispatched && r.compiled <= r.dispatched,
        "{r:?}, {at_build} dispatched by the build"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
