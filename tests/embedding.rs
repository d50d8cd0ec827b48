//! The README's embedding example, run from a working directory that is not the repository
//! (as a crate that depends on this one would run it). Its own test binary: it changes the
//! process's working directory.

use std::sync::Arc;

use cobevmoe::{AdapterChoice, Engine, GpuContext, RunOptions, Scene};

#[test]
fn the_readme_example_runs_from_any_working_directory() {
    let elsewhere = std::env::temp_dir();
    std::env::set_current_dir(&elsewhere).unwrap();
    // The README's lines:
    let ctx = Arc::new(GpuContext::new(AdapterChoice::Auto).unwrap());
    let mut engine = Engine::load(ctx, cobevmoe::DEFAULT_MODEL).unwrap();
    let scene = Scene::open(cobevmoe::SAMPLE_SCENE).unwrap();
    let frame = engine.run(&scene, RunOptions::default()).unwrap();
    assert_eq!(frame.kept, vec![0, 1, 2]);
    assert_eq!(frame.fused.len(), 128 * 32 * 32);

    // The camera lines.
    let cameras = Scene::open(cobevmoe::SAMPLE_CAMERA_SCENE).unwrap();
    let cams = cameras.cameras.as_ref().expect("a camera scene");
    let maps = engine.encode(cams).unwrap();
    let c = engine.config();
    let shape = [cams.shape[0], c.channels(), c.height(), c.width()];
    let received = Scene::new(maps, shape, cameras.placement.clone()).unwrap();
    let frame = engine.run(&received, RunOptions::default()).unwrap();
    assert_eq!(frame.kept, vec![0, 1, 2]);
}
