//! The C API against the Rust API on the shipped model and its sample: the C and C++ examples
//! compiled with the system compilers and run, their class maps byte for byte those of
//! `Engine::run_with_messages` (and `Engine::run`); and the boundary: NULL pointers, a bad
//! weights path, small buffers, malformed messages, cameras to a message.

use std::ffi::{CStr, CString};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::ptr::{null, null_mut};
use std::sync::{Arc, Mutex, Once, OnceLock};

use cobevmoe::message::Encoding;
use cobevmoe::{Ego, EgoInput, Engine, GpuContext, MessageOptions, Placement, RunOptions, Scene};
use cobevmoe_c::*;

const EGO_ID: u32 = 10;
const T: i64 = 5_000_000;

/// Every test's first call: the kernel choice fixed (the profile's rule) for the engines the
/// C API makes in this process and the examples make in theirs, so all compute the same bits.
/// Set once, before any thread reads the environment (the other tests wait on the Once).
fn setup() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| std::env::set_var("COBEVMOE_TUNE", "rule"));
}

fn last_error() -> String {
    unsafe { CStr::from_ptr(cbm_last_error()) }
        .to_string_lossy()
        .into_owned()
}

fn cstr(s: &str) -> CString {
    CString::new(s).unwrap()
}

/// The Rust API's engine, on a context of the same choice.
fn rust_engine() -> &'static Mutex<Engine> {
    static E: OnceLock<Mutex<Engine>> = OnceLock::new();
    E.get_or_init(|| {
        setup();
        let ctx = Arc::new(GpuContext::new(cobevmoe::AdapterChoice::Auto).unwrap());
        Mutex::new(Engine::load(ctx, cobevmoe::DEFAULT_MODEL).unwrap())
    })
}

struct CEngine(*mut cbm_engine);
// The tests hand the engine between threads under a mutex, as the header allows.
unsafe impl Send for CEngine {}

fn c_engine() -> &'static Mutex<CEngine> {
    static E: OnceLock<Mutex<CEngine>> = OnceLock::new();
    E.get_or_init(|| {
        setup();
        let mut e = null_mut();
        let path = cstr(cobevmoe::DEFAULT_MODEL);
        let s = unsafe { cbm_engine_create(path.as_ptr(), null(), &mut e) };
        assert_eq!(s, CBM_OK, "{}", last_error());
        Mutex::new(CEngine(e))
    })
}

fn poses(scene: &Scene) -> Vec<[f64; 6]> {
    match &scene.placement {
        Placement::Poses(p) => p.clone(),
        _ => panic!("the sample places its cars by poses"),
    }
}

/// The sample's collaborators as the examples make them: ids 11, 12, 20 ms before the frame.
fn collaborators(engine: &Engine, scene: &Scene, e: Encoding) -> Vec<Vec<u8>> {
    let per: usize = engine.map_shape().iter().product();
    let p = poses(scene);
    (1..scene.agents())
        .map(|i| {
            let map = &scene.features[i * per..(i + 1) * per];
            let m = engine.message(EGO_ID + i as u32, p[i], T - 20_000, map, e);
            m.unwrap().to_bytes().unwrap()
        })
        .collect()
}

/// The class maps of the Rust API's frame from the ego's map and `messages`, heads in order.
fn rust_class_maps(messages: &[Vec<u8>]) -> Vec<u8> {
    let scene = Scene::open(cobevmoe::SAMPLE_SCENE).unwrap();
    let mut engine = rust_engine().lock().unwrap_or_else(|p| p.into_inner());
    let per: usize = engine.map_shape().iter().product();
    let ego = Ego {
        agent_id: EGO_ID,
        pose: poses(&scene)[0],
        time_us: T,
        input: EgoInput::Map(&scene.features[..per]),
    };
    let views: Vec<&[u8]> = messages.iter().map(|m| &m[..]).collect();
    let (frame, _) = engine
        .run_with_messages(&ego, &views, MessageOptions::default())
        .unwrap();
    frame
        .segmentation
        .iter()
        .flat_map(|s| s.map.clone())
        .collect()
}

/// Where cargo put the libraries it built for this test: beside the test binary, in
/// `target/<profile>/deps` (`cargo test` does not copy them up to `target/<profile>`, where
/// `cargo build` leaves them: those could be an older build's).
fn library_dir() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let dir = exe.parent().unwrap().to_path_buf();
    for lib in ["libcobevmoe_c.a", "libcobevmoe_c.so"] {
        assert!(
            dir.join(lib).is_file(),
            "{} is missing: cargo builds it with this test (cargo test -p cobevmoe-capi)",
            dir.join(lib).display()
        );
    }
    dir
}

/// Runs a compiler; a missing one fails the test by name (CI installs build-essential).
fn compile(compiler_env: &str, default: &str, args: &[&str]) {
    let compiler = std::env::var(compiler_env).unwrap_or_else(|_| default.to_string());
    let out = Command::new(&compiler).args(args).output().unwrap_or_else(|e| {
        panic!(
            "no C/C++ compiler '{compiler}' ({e}): install one (Debian: apt-get install build-essential) or set {compiler_env}"
        )
    });
    assert!(
        out.status.success(),
        "{compiler} {args:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn run_example(exe: &Path, out: &Path) -> Vec<u8> {
    let o = Command::new(exe)
        .args([cobevmoe::DEFAULT_MODEL, cobevmoe::SAMPLE_SCENE])
        .arg(out)
        .env("COBEVMOE_TUNE", "rule")
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", exe.display()));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(o.status.success(), "{} failed:\n{text}", exe.display());
    assert!(
        text.contains("message 0 from agent 11: fused in slot 1"),
        "{text}"
    );
    assert!(
        text.contains("message 1 from agent 12: fused in slot 2"),
        "{text}"
    );
    std::fs::read(out).unwrap()
}

#[test]
fn the_c_and_cpp_examples_compute_the_rust_apis_class_maps() {
    setup();
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/..");
    let include = format!("-I{root}/include");
    let lib = library_dir();
    let dir = std::env::temp_dir().join(format!("cobevmoe-capi-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (c_exe, cpp_exe) = (dir.join("example_c"), dir.join("example_cpp"));
    // C against the static library, C++ against the shared one: both ways a stack links.
    let c_src = format!("{root}/examples/c/cobevmoe_example.c");
    let static_lib = lib.join("libcobevmoe_c.a");
    compile(
        "CC",
        "cc",
        &[
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            &include,
            &c_src,
            static_lib.to_str().unwrap(),
            "-lm",
            "-lpthread",
            "-ldl",
            "-o",
            c_exe.to_str().unwrap(),
        ],
    );
    let cpp_src = format!("{root}/examples/cpp/cobevmoe_example.cpp");
    let libdir = format!("-L{}", lib.display());
    let rpath = format!("-Wl,-rpath,{}", lib.display());
    compile(
        "CXX",
        "c++",
        &[
            "-std=c++17",
            "-Wall",
            "-Wextra",
            "-Werror",
            &include,
            &cpp_src,
            &libdir,
            "-lcobevmoe_c",
            &rpath,
            "-o",
            cpp_exe.to_str().unwrap(),
        ],
    );

    let scene = Scene::open(cobevmoe::SAMPLE_SCENE).unwrap();
    let expected = {
        let engine = rust_engine().lock().unwrap_or_else(|p| p.into_inner());
        let msgs = collaborators(&engine, &scene, Encoding::F32);
        drop(engine);
        rust_class_maps(&msgs)
    };
    // The frame from messages is the scene's frame (f32 messages carry the maps exactly).
    let direct: Vec<u8> = {
        let mut engine = rust_engine().lock().unwrap_or_else(|p| p.into_inner());
        let frame = engine.run(&scene, RunOptions::default()).unwrap();
        frame
            .segmentation
            .iter()
            .flat_map(|s| s.map.clone())
            .collect()
    };
    assert_eq!(expected, direct);
    assert_eq!(expected.len(), 2 * 256 * 256);

    let c = run_example(&c_exe, &dir.join("c.bin"));
    assert!(
        c == expected,
        "the C example's class maps differ from the Rust API's ({} bytes, {} expected; first difference at {:?})",
        c.len(),
        expected.len(),
        c.iter().zip(&expected).position(|(a, b)| a != b)
    );
    let cpp = run_example(&cpp_exe, &dir.join("cpp.bin"));
    assert!(
        cpp == expected,
        "the C++ example's class maps differ from the Rust API's ({} bytes, {} expected; first difference at {:?})",
        cpp.len(),
        expected.len(),
        cpp.iter().zip(&expected).position(|(a, b)| a != b)
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn null_pointers_are_refused_with_their_names() {
    setup();
    unsafe {
        let mut e = std::ptr::dangling_mut::<cbm_engine>();
        assert_eq!(cbm_engine_create(null(), null(), &mut e), CBM_ERR_INPUT);
        assert!(e.is_null(), "the handle is NULL after a failure");
        assert!(
            last_error().contains("the weights path is NULL"),
            "{}",
            last_error()
        );
        let p = cstr(cobevmoe::DEFAULT_MODEL);
        assert_eq!(
            cbm_engine_create(p.as_ptr(), null(), null_mut()),
            CBM_ERR_INPUT
        );
        assert!(last_error().contains("out"), "{}", last_error());

        let mut info = std::mem::zeroed::<cbm_model_info>();
        assert_eq!(cbm_engine_info(null(), &mut info), CBM_ERR_INPUT);
        assert!(last_error().contains("engine is NULL"), "{}", last_error());
        let mut frame = null_mut();
        let ego = std::mem::zeroed::<cbm_ego>();
        assert_eq!(
            cbm_run_frame(null_mut(), &ego, null(), 0, 0, &mut frame),
            CBM_ERR_INPUT
        );
        assert_eq!(cbm_frame_info(null(), null_mut()), CBM_ERR_INPUT);
        assert!(last_error().contains("frame is NULL"), "{}", last_error());
        let mut len = 0;
        assert_eq!(
            cbm_frame_class_map(null(), 0, null_mut(), 0, &mut len),
            CBM_ERR_INPUT
        );
        let mut scene = null_mut();
        assert_eq!(cbm_scene_open(null(), &mut scene), CBM_ERR_INPUT);
        // Destroying NULL is allowed, as free(NULL) is.
        cbm_engine_destroy(null_mut());
        cbm_frame_destroy(null_mut());
        cbm_scene_destroy(null_mut());

        let guard = c_engine().lock().unwrap_or_else(|p| p.into_inner());
        let engine = guard.0;
        // The ego gives neither its map nor its cameras.
        assert_eq!(
            cbm_run_frame(engine, &ego, null(), 0, 0, &mut frame),
            CBM_ERR_INPUT
        );
        assert!(
            last_error().contains("exactly one of map and cameras"),
            "{}",
            last_error()
        );
        assert!(frame.is_null());
        // A message whose data is NULL but whose length is not.
        let s = Scene::open(cobevmoe::SAMPLE_SCENE).unwrap();
        let per = 128 * 32 * 32;
        let mut ego = std::mem::zeroed::<cbm_ego>();
        ego.pose = poses(&s)[0];
        ego.map = s.features.as_ptr();
        ego.map_len = per;
        let bad = [cbm_message {
            data: null(),
            len: 10,
        }];
        assert_eq!(
            cbm_run_frame(engine, &ego, bad.as_ptr(), 1, 0, &mut frame),
            CBM_ERR_INPUT
        );
        assert!(
            last_error().contains("message 0's data is NULL"),
            "{}",
            last_error()
        );
        // A pose that is NULL.
        let mut len = 0;
        let mut buf = vec![0u8; 1 << 20];
        assert_eq!(
            cbm_message_from_map(
                engine,
                s.features.as_ptr(),
                per,
                1,
                null(),
                0,
                CBM_ENCODING_F32,
                buf.as_mut_ptr(),
                buf.len(),
                &mut len
            ),
            CBM_ERR_INPUT
        );
        assert!(
            last_error().contains("the pose is NULL"),
            "{}",
            last_error()
        );
    }
}

#[test]
fn a_bad_weights_path_is_an_io_error_naming_it() {
    setup();
    let missing = cstr("/nonexistent/cobevmoe.safetensors");
    let mut e = null_mut();
    let s = unsafe { cbm_engine_create(missing.as_ptr(), null(), &mut e) };
    assert_eq!(s, CBM_ERR_IO);
    assert!(e.is_null());
    let msg = last_error();
    assert!(msg.contains("/nonexistent/cobevmoe.safetensors"), "{msg}");
    // A file that is there but no model: the model's fault, not the file system's.
    let not_weights = cstr(cobevmoe::SAMPLE_SCENE);
    let s = unsafe { cbm_engine_create(not_weights.as_ptr(), null(), &mut e) };
    assert_eq!(s, CBM_ERR_MODEL, "{}", last_error());
    assert!(e.is_null());
    // The message is per thread: another thread's last call succeeded and says nothing.
    std::thread::spawn(|| {
        assert_eq!(cbm_abi_version(), CBM_ABI_VERSION);
        assert_eq!(last_error(), "");
    })
    .join()
    .unwrap();
    assert!(last_error().contains("weights file"), "{}", last_error());
}

#[test]
fn small_buffers_are_refused_untouched_with_the_size_needed() {
    setup();
    let s = Scene::open(cobevmoe::SAMPLE_SCENE).unwrap();
    let guard = c_engine().lock().unwrap_or_else(|p| p.into_inner());
    let engine = guard.0;
    let per = 128 * 32 * 32;
    let pose = poses(&s)[1];
    unsafe {
        let mut needed = 0;
        let code = CBM_ENCODING_F16;
        let map = s.features[per..].as_ptr();
        let st = cbm_message_from_map(
            engine,
            map,
            per,
            11,
            pose.as_ptr(),
            T,
            code,
            null_mut(),
            0,
            &mut needed,
        );
        assert_eq!(st, CBM_OK, "{}", last_error());
        assert_eq!(needed, 262_244, "docs/message-format.md's f16 size");
        let mut buf = vec![0xa5u8; needed];
        let mut len = 0;
        let st = cbm_message_from_map(
            engine,
            map,
            per,
            11,
            pose.as_ptr(),
            T,
            code,
            buf.as_mut_ptr(),
            needed - 1,
            &mut len,
        );
        assert_eq!(st, CBM_ERR_BUFFER_TOO_SMALL);
        assert_eq!(len, needed);
        assert!(
            last_error().contains(&format!(
                "needs {needed} bytes, the buffer holds {}",
                needed - 1
            )),
            "{}",
            last_error()
        );
        assert!(
            buf.iter().all(|&b| b == 0xa5),
            "a refused buffer is left untouched"
        );
        let st = cbm_message_from_map(
            engine,
            map,
            per,
            11,
            pose.as_ptr(),
            T,
            code,
            buf.as_mut_ptr(),
            needed,
            &mut len,
        );
        assert_eq!(st, CBM_OK, "{}", last_error());
        let rust = rust_engine().lock().unwrap_or_else(|p| p.into_inner());
        let want = rust
            .message(11, pose, T, &s.features[per..2 * per], Encoding::F16)
            .unwrap();
        assert_eq!(buf, want.to_bytes().unwrap());
        drop(rust);
        // A map of the wrong length, an unknown encoding: refused with their own messages.
        let st = cbm_message_from_map(
            engine,
            map,
            per - 1,
            11,
            pose.as_ptr(),
            T,
            code,
            buf.as_mut_ptr(),
            needed,
            &mut len,
        );
        assert_eq!(st, CBM_ERR_INPUT);
        assert!(last_error().contains("values"), "{}", last_error());
        let st = cbm_message_from_map(
            engine,
            map,
            per,
            11,
            pose.as_ptr(),
            T,
            7,
            buf.as_mut_ptr(),
            needed,
            &mut len,
        );
        assert_eq!(st, CBM_ERR_INPUT);
        assert!(last_error().contains("encoding 7"), "{}", last_error());
        // The same of a camera message: sized without encoding anything.
        let st = cbm_encode_message(
            engine,
            null(),
            1,
            pose.as_ptr(),
            T,
            CBM_ENCODING_INT8,
            null_mut(),
            0,
            &mut len,
        );
        assert_eq!(st, CBM_OK, "{}", last_error());
        assert_eq!(len, 131_812);
        let st = cbm_encode_message(
            engine,
            null(),
            1,
            pose.as_ptr(),
            T,
            CBM_ENCODING_INT8,
            buf.as_mut_ptr(),
            100,
            &mut len,
        );
        assert_eq!(st, CBM_ERR_BUFFER_TOO_SMALL);
    }
}

#[test]
fn malformed_messages_are_refused_and_the_frame_is_the_others() {
    setup();
    let scene = Scene::open(cobevmoe::SAMPLE_SCENE).unwrap();
    let good = {
        let engine = rust_engine().lock().unwrap_or_else(|p| p.into_inner());
        collaborators(&engine, &scene, Encoding::F32)
    };
    let mut flipped = good[1].clone();
    flipped[200] ^= 1; // its CRC-32 no longer matches
    let garbage = b"not a message".to_vec();
    let sent = [good[0].clone(), flipped, garbage, Vec::new()];
    let list: Vec<cbm_message> = sent
        .iter()
        .map(|m| cbm_message {
            data: m.as_ptr(),
            len: m.len(),
        })
        .collect();
    let per = 128 * 32 * 32;
    let guard = c_engine().lock().unwrap_or_else(|p| p.into_inner());
    let mut ego = unsafe { std::mem::zeroed::<cbm_ego>() };
    ego.agent_id = EGO_ID;
    ego.pose = poses(&scene)[0];
    ego.time_us = T;
    ego.map = scene.features.as_ptr();
    ego.map_len = per;
    let mut frame = null_mut();
    unsafe {
        let st = cbm_run_frame(
            guard.0,
            &ego,
            list.as_ptr(),
            list.len(),
            CBM_DEFAULT_MAX_AGE_US,
            &mut frame,
        );
        assert_eq!(st, CBM_OK, "{}", last_error());
        let mut sum = std::mem::zeroed::<cbm_frame_summary>();
        assert_eq!(cbm_frame_info(frame, &mut sum), CBM_OK);
        assert_eq!((sum.receipts, sum.slots_used, sum.heads), (4, 2, 2));
        let receipt = |i| {
            let mut r = std::mem::zeroed::<cbm_receipt>();
            assert_eq!(cbm_frame_receipt(frame, i, &mut r), CBM_OK);
            let text = CStr::from_ptr(r.text).to_string_lossy().into_owned();
            (r.outcome, r.slot, r.has_agent_id, r.agent_id, text)
        };
        let (o, slot, has, id, _) = receipt(0);
        assert_eq!((o, slot, has, id), (CBM_FUSED, 1, 1, 11));
        let (o, _, has, id, text) = receipt(1);
        // A message whose checksum fails is not read far enough to trust its sender's id.
        assert_eq!((o, has, id), (CBM_REFUSED_MALFORMED, 0, 0), "{text}");
        assert!(text.contains("checksum") || text.contains("CRC"), "{text}");
        let (o, _, has, _, text) = receipt(2);
        assert_eq!((o, has), (CBM_REFUSED_MALFORMED, 0), "{text}");
        let (o, _, _, _, text) = receipt(3);
        assert_eq!(o, CBM_REFUSED_MALFORMED, "{text}");
        let mut r = std::mem::zeroed::<cbm_receipt>();
        assert_eq!(cbm_frame_receipt(frame, 4, &mut r), CBM_ERR_INPUT);
        assert!(last_error().contains("the frame has 4"), "{}", last_error());

        // The class maps: the frame of the valid message alone, byte for byte.
        let mut maps = Vec::new();
        for h in 0..sum.heads {
            let mut len = 0;
            assert_eq!(
                cbm_frame_class_map(frame, h, null_mut(), 0, &mut len),
                CBM_OK
            );
            let mut small = vec![7u8; len - 1];
            assert_eq!(
                cbm_frame_class_map(frame, h, small.as_mut_ptr(), small.len(), &mut len),
                CBM_ERR_BUFFER_TOO_SMALL
            );
            assert!(small.iter().all(|&b| b == 7));
            let mut map = vec![0u8; len];
            assert_eq!(
                cbm_frame_class_map(frame, h, map.as_mut_ptr(), len, &mut len),
                CBM_OK
            );
            maps.extend(map);
        }
        assert_eq!(
            cbm_frame_class_map(frame, 2, null_mut(), 0, &mut 0),
            CBM_ERR_INPUT
        );
        cbm_frame_destroy(frame);
        drop(guard);
        assert!(
            maps == rust_class_maps(&good[..1]),
            "the frame differs from the valid message's"
        );
    }
}

#[test]
fn cameras_become_the_rust_apis_message_and_frame() {
    setup();
    let cams = Scene::open(cobevmoe::SAMPLE_CAMERA_SCENE).unwrap();
    let all = cams.cameras.as_ref().expect("a camera scene");
    let [_, m, h, w] = all.shape;
    // Agent 1's cameras, as a vehicle holds its own: row-major matrices.
    let per_agent = m * h * w * 3;
    let images = all.images[per_agent..2 * per_agent].to_vec();
    let k: Vec<f64> = all.intrinsics[m..2 * m]
        .iter()
        .flat_map(|k| k.transpose().as_slice().to_vec())
        .collect();
    let e: Vec<f64> = all.extrinsics[m..2 * m]
        .iter()
        .flat_map(|e| e.transpose().as_slice().to_vec())
        .collect();
    let c = cbm_cameras {
        images: images.as_ptr(),
        cameras: m as u32,
        height: h as u32,
        width: w as u32,
        intrinsics: k.as_ptr(),
        extrinsics: e.as_ptr(),
    };
    let pose = poses(&cams)[1];
    let guard = c_engine().lock().unwrap_or_else(|p| p.into_inner());
    let mut buf = vec![0u8; 300_000];
    let mut len = 0;
    let st = unsafe {
        cbm_encode_message(
            guard.0,
            &c,
            11,
            pose.as_ptr(),
            T,
            CBM_ENCODING_F16,
            buf.as_mut_ptr(),
            buf.len(),
            &mut len,
        )
    };
    assert_eq!(st, CBM_OK, "{}", last_error());
    buf.truncate(len);
    // A bad calibration is the input's fault, with the library's message.
    let mut singular = k.clone();
    singular[..9].fill(0.0);
    let bad = cbm_cameras {
        intrinsics: singular.as_ptr(),
        ..c
    };
    let st = unsafe {
        cbm_encode_message(
            guard.0,
            &bad,
            11,
            pose.as_ptr(),
            T,
            1,
            buf.as_mut_ptr(),
            300_000,
            &mut 0,
        )
    };
    drop(guard);
    assert_eq!(st, CBM_ERR_INPUT);
    assert!(
        last_error().contains("intrinsics of agent 0, camera 0"),
        "{}",
        last_error()
    );

    let one = cobevmoe::scene::Cameras {
        images,
        shape: [1, m, h, w],
        intrinsics: all.intrinsics[m..2 * m].to_vec(),
        extrinsics: all.extrinsics[m..2 * m].to_vec(),
    };
    let mut rust = rust_engine().lock().unwrap_or_else(|p| p.into_inner());
    let want = rust
        .encode_messages(&one, &[11], &[pose], T, Encoding::F16)
        .unwrap();
    assert_eq!(
        buf,
        want[0].to_bytes().unwrap(),
        "the C API's message of the cameras"
    );

    // The ego by its cameras (agent 0's), fusing that message: the Rust API's frame.
    let own = cobevmoe::scene::Cameras {
        images: all.images[..per_agent].to_vec(),
        shape: [1, m, h, w],
        intrinsics: all.intrinsics[..m].to_vec(),
        extrinsics: all.extrinsics[..m].to_vec(),
    };
    let ego = Ego {
        agent_id: EGO_ID,
        pose: poses(&cams)[0],
        time_us: T,
        input: EgoInput::Cameras(&own),
    };
    let (frame, _) = rust
        .run_with_messages(&ego, &[&buf[..]], MessageOptions::default())
        .unwrap();
    drop(rust);
    let expected: Vec<u8> = frame
        .segmentation
        .iter()
        .flat_map(|s| s.map.clone())
        .collect();
    let k0: Vec<f64> = all.intrinsics[..m]
        .iter()
        .flat_map(|k| k.transpose().as_slice().to_vec())
        .collect();
    let e0: Vec<f64> = all.extrinsics[..m]
        .iter()
        .flat_map(|e| e.transpose().as_slice().to_vec())
        .collect();
    let c0 = cbm_cameras {
        images: own.images.as_ptr(),
        intrinsics: k0.as_ptr(),
        extrinsics: e0.as_ptr(),
        ..c
    };
    let mut ego = unsafe { std::mem::zeroed::<cbm_ego>() };
    ego.agent_id = EGO_ID;
    ego.pose = poses(&cams)[0];
    ego.time_us = T;
    ego.cameras = &c0;
    let msg = [cbm_message {
        data: buf.as_ptr(),
        len: buf.len(),
    }];
    let guard = c_engine().lock().unwrap_or_else(|p| p.into_inner());
    let mut frame = null_mut();
    let mut maps = Vec::new();
    unsafe {
        let st = cbm_run_frame(guard.0, &ego, msg.as_ptr(), 1, 0, &mut frame);
        assert_eq!(st, CBM_OK, "{}", last_error());
        let mut r = std::mem::zeroed::<cbm_receipt>();
        assert_eq!(cbm_frame_receipt(frame, 0, &mut r), CBM_OK);
        assert_eq!((r.outcome, r.slot, r.agent_id), (CBM_FUSED, 1, 11));
        for head in 0..2 {
            let mut len = 0;
            assert_eq!(
                cbm_frame_class_map(frame, head, null_mut(), 0, &mut len),
                CBM_OK
            );
            let mut map = vec![0u8; len];
            let st = cbm_frame_class_map(frame, head, map.as_mut_ptr(), len, &mut len);
            assert_eq!(st, CBM_OK);
            maps.extend(map);
        }
        cbm_frame_destroy(frame);
    }
    assert!(
        maps == expected,
        "the frame from the ego's cameras differs from the Rust API's"
    );
}

/// `(struct, size, [(field, offset)])` of each struct the header shares with Rust.
macro_rules! layouts {
    ($($t:ident { $($f:ident),* })*) => {
        vec![$((
            stringify!($t),
            std::mem::size_of::<$t>(),
            vec![$((stringify!($f), std::mem::offset_of!($t, $f))),*],
        )),*]
    };
}

#[test]
fn the_header_structs_have_the_rust_layouts() {
    setup();
    let layouts = layouts! {
        cbm_model_info { slots, channels, height, width, heads, class_map_size, fingerprint }
        cbm_head_info { name, classes, size }
        cbm_cameras { images, cameras, height, width, intrinsics, extrinsics }
        cbm_ego { agent_id, pose, time_us, map, map_len, cameras }
        cbm_message { data, len }
        cbm_receipt { outcome, slot, has_agent_id, agent_id, text }
        cbm_frame_summary { heads, receipts, slots_used }
        cbm_agent { map, map_len, pose }
    };
    // A C program printing the same numbers as the system compiler lays the header out.
    let mut src = String::from(
        "#include <stddef.h>\n#include <stdio.h>\n#include \"cobevmoe.h\"\nint main(void) {\n",
    );
    let mut want = String::new();
    for (t, size, fields) in &layouts {
        src += &format!("  printf(\"{t} %zu\\n\", sizeof({t}));\n");
        want += &format!("{t} {size}\n");
        for (f, off) in fields {
            src += &format!("  printf(\"{t}.{f} %zu\\n\", offsetof({t}, {f}));\n");
            want += &format!("{t}.{f} {off}\n");
        }
    }
    src += "  return 0;\n}\n";
    let dir = std::env::temp_dir().join(format!("cobevmoe-capi-layout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (c, exe) = (dir.join("layout.c"), dir.join("layout"));
    std::fs::write(&c, src).unwrap();
    let include = format!("-I{}/../include", env!("CARGO_MANIFEST_DIR"));
    compile(
        "CC",
        "cc",
        &[
            "-std=c99",
            "-Wall",
            "-Werror",
            &include,
            c.to_str().unwrap(),
            "-o",
            exe.to_str().unwrap(),
        ],
    );
    let out = Command::new(&exe).output().unwrap();
    let got = String::from_utf8(out.stdout).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(
        got, want,
        "the C compiler's layout (left) against Rust's (right)"
    );
}
