// The README's embedding example, as it stands there (tests/embedding.rs holds the two equal
// and runs it): `cargo run --release --example embed`.
use std::sync::Arc;

use cobevmoe::{AdapterChoice, Engine, GpuContext, RunOptions, Scene};

fn main() -> Result<(), cobevmoe::Error> {
    let ctx = Arc::new(GpuContext::new(AdapterChoice::Auto)?); // once
    let mut engine = Engine::load(ctx, cobevmoe::DEFAULT_MODEL)?; // once; or your weights' path
    let scene = Scene::open(cobevmoe::SAMPLE_SCENE)?; // or Scene::new(...)
    let frame = engine.run(&scene, RunOptions::default())?; // per frame: one submission
    println!("slots hold {:?}, dropped {:?}", frame.kept, frame.dropped);

    // Camera input. A vehicle encodes its own cameras and sends the map ...
    let cameras = Scene::open(cobevmoe::SAMPLE_CAMERA_SCENE)?;
    let cams = cameras.cameras.as_ref().expect("a camera scene");
    // [N, C, H, W], all agents in one submission
    let maps = engine.encode(cams)?;

    // ... and the ego fuses the maps it received with its own (or runs the camera scene
    // itself: engine.run(&cameras, ...) encodes every kept agent in the frame's one submission).
    let c = engine.config();
    let shape = [cams.shape[0], c.channels(), c.height(), c.width()];
    let received = Scene::new(maps, shape, cameras.placement.clone())?;
    let frame = engine.run(&received, RunOptions::default())?;
    for s in &frame.segmentation {
        println!("{}: {} x {} classes per cell", s.name, s.size, s.size);
    }
    Ok(())
}
