//! The C API of cobevmoe: `include/cobevmoe.h` (docs/c-api.md) over `libcobevmoe_c.so` and
//! `libcobevmoe_c.a`. Opaque handles, a status code per call with its message in
//! [`cbm_last_error`], outputs into caller-owned buffers (a size query first). Every entry point
//! runs inside [`guard`]: no Rust panic crosses the boundary. `tests/header.rs` holds the header
//! and these functions to the same names, parameter counts and constants.
#![allow(non_camel_case_types)]
// The entry points check every pointer they dereference for null; validity beyond that is the
// caller's contract, stated in the header.
#![allow(clippy::missing_safety_doc)]

use std::cell::RefCell;
use std::ffi::{c_char, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Arc;

use cobevmoe::message::{Encoding, Refusal};
use cobevmoe::model::geometry::DropReason;
use cobevmoe::model::Weights;
use cobevmoe::scene::Cameras;
use cobevmoe::{
    AdapterChoice, Ego, EgoInput, Engine, Error, GpuContext, MessageOptions, Outcome, Placement,
    Scene, Segmentation,
};
use nalgebra::{Matrix3, Matrix4};

/// The header's `CBM_ABI_VERSION`: bumped by any change a compiled caller would notice.
pub const CBM_ABI_VERSION: u32 = 1;
pub const CBM_DEFAULT_MAX_AGE_US: i64 = cobevmoe::message::DEFAULT_MAX_AGE_US;

pub type cbm_status = i32;
pub const CBM_OK: cbm_status = 0;
pub const CBM_ERR_INPUT: cbm_status = 1;
pub const CBM_ERR_IO: cbm_status = 2;
pub const CBM_ERR_MODEL: cbm_status = 3;
pub const CBM_ERR_GPU: cbm_status = 4;
pub const CBM_ERR_NON_FINITE: cbm_status = 5;
pub const CBM_ERR_BUFFER_TOO_SMALL: cbm_status = 6;
pub const CBM_ERR_PANIC: cbm_status = 7;

pub const CBM_ENCODING_F32: u32 = 0;
pub const CBM_ENCODING_F16: u32 = 1;
pub const CBM_ENCODING_INT8: u32 = 2;

pub const CBM_FUSED: i32 = 0;
pub const CBM_REFUSED_MALFORMED: i32 = 1;
pub const CBM_REFUSED_FINGERPRINT: i32 = 2;
pub const CBM_REFUSED_SHAPE: i32 = 3;
pub const CBM_REFUSED_STALE: i32 = 4;
pub const CBM_REFUSED_FUTURE: i32 = 5;
pub const CBM_REFUSED_DUPLICATE_AGENT: i32 = 6;
pub const CBM_DROPPED_OUT_OF_RANGE: i32 = 7;
pub const CBM_DROPPED_TOO_MANY_AGENTS: i32 = 8;
pub const CBM_DROPPED_TILTED: i32 = 9;

/// An engine and whether a call on it panicked (its state is then unknown).
pub struct cbm_engine {
    engine: Engine,
    poisoned: bool,
}

/// A scene file, read once; read-only afterwards.
pub struct cbm_scene {
    scene: Scene,
}

/// A frame's results: the class maps and, per message, its receipt (texts owned here).
pub struct cbm_frame {
    heads: Vec<(CString, Segmentation)>,
    receipts: Vec<cbm_receipt>,
    _texts: Vec<CString>,
    slots_used: u32,
}

#[repr(C)]
pub struct cbm_model_info {
    pub slots: u32,
    pub channels: u32,
    pub height: u32,
    pub width: u32,
    pub heads: u32,
    pub class_map_size: u32,
    pub fingerprint: u64,
}

#[repr(C)]
pub struct cbm_head_info {
    pub name: *const c_char,
    pub classes: u32,
    pub size: u32,
}

#[repr(C)]
pub struct cbm_cameras {
    pub images: *const u8,
    pub cameras: u32,
    pub height: u32,
    pub width: u32,
    pub intrinsics: *const f64,
    pub extrinsics: *const f64,
}

#[repr(C)]
pub struct cbm_ego {
    pub agent_id: u32,
    pub pose: [f64; 6],
    pub time_us: i64,
    pub map: *const f32,
    pub map_len: usize,
    pub cameras: *const cbm_cameras,
}

#[repr(C)]
pub struct cbm_message {
    pub data: *const u8,
    pub len: usize,
}

#[repr(C)]
#[derive(Clone, Copy)]
pub struct cbm_receipt {
    pub outcome: i32,
    pub slot: i32,
    pub has_agent_id: i32,
    pub agent_id: u32,
    pub text: *const c_char,
}

#[repr(C)]
pub struct cbm_frame_summary {
    pub heads: u32,
    pub receipts: u32,
    pub slots_used: u32,
}

#[repr(C)]
pub struct cbm_agent {
    pub map: *const f32,
    pub map_len: usize,
    pub pose: [f64; 6],
}

// One engine is driven from one thread at a time (every call takes it whole); distinct engines,
// each its own GPU context, may run on distinct threads. Checked here, not assumed.
const _: fn() = || {
    fn send<T: Send>() {}
    fn sync<T: Sync>() {}
    send::<cbm_engine>();
    sync::<Engine>();
    sync::<Scene>();
};

/// A failed call: its status and message.
pub struct Fault {
    status: cbm_status,
    message: String,
}

fn fault(status: cbm_status, message: impl Into<String>) -> Fault {
    Fault {
        status,
        message: message.into(),
    }
}

fn input(message: impl Into<String>) -> Fault {
    fault(CBM_ERR_INPUT, message)
}

impl From<Error> for Fault {
    fn from(e: Error) -> Fault {
        let status = match &e {
            Error::NoAdapter { .. }
            | Error::DeviceRequest { .. }
            | Error::Gpu { .. }
            | Error::WaitLimit { .. }
            | Error::Capacity(_)
            | Error::Kernel(_) => CBM_ERR_GPU,
            Error::WeightsFormat(_)
            | Error::MissingTensor(_)
            | Error::TensorShape { .. }
            | Error::TensorDtype { .. }
            | Error::TensorValue { .. }
            | Error::Config(_) => CBM_ERR_MODEL,
            Error::NonFinite(_) => CBM_ERR_NON_FINITE,
            Error::Io { .. } | Error::Output(_) => CBM_ERR_IO,
            // Stream: a whole-frame call while streamed frames are in flight (the C API runs
            // whole frames only, so only a misuse of the Rust side could reach it).
            Error::Scene(_) | Error::Input(_) | Error::Message(_) | Error::Stream(_) => {
                CBM_ERR_INPUT
            }
        };
        fault(status, e.to_string())
    }
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(message: &str) {
    // An interior NUL would end the C string early; it cannot come from our messages, but a
    // path or a panic payload could carry one.
    let c = CString::new(message.replace('\0', "\\0")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

/// Runs one entry point's body: its status, its message for [`cbm_last_error`] ("" on
/// success), and a panic turned into `CBM_ERR_PANIC` instead of unwinding into C (undefined
/// behaviour).
pub fn guard(body: impl FnOnce() -> Result<(), Fault>) -> cbm_status {
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => {
            set_last_error("");
            CBM_OK
        }
        Ok(Err(f)) => {
            set_last_error(&f.message);
            f.status
        }
        Err(payload) => {
            let what = payload
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "no message".into());
            set_last_error(&format!(
                "internal error: a Rust panic, caught at the C boundary ({what}); an engine it happened in is unusable: destroy it"
            ));
            CBM_ERR_PANIC
        }
    }
}

/// A call's engine, refused when null or when an earlier call on it panicked.
unsafe fn engine_mut<'a>(p: *mut cbm_engine) -> Result<&'a mut cbm_engine, Fault> {
    let h = p
        .as_mut()
        .ok_or_else(|| input("the engine is NULL: create one with cbm_engine_create"))?;
    if h.poisoned {
        return Err(fault(
            CBM_ERR_PANIC,
            "this engine panicked in an earlier call and its state is unknown: destroy it and create another",
        ));
    }
    Ok(h)
}

/// Runs `f` on the engine; a panic out of `f` leaves the engine marked poisoned.
fn on_engine<T>(
    h: &mut cbm_engine,
    f: impl FnOnce(&mut Engine) -> Result<T, Fault>,
) -> Result<T, Fault> {
    h.poisoned = true;
    let r = f(&mut h.engine);
    h.poisoned = false;
    r
}

fn out_ptr<'a, T>(p: *mut T, what: &str) -> Result<&'a mut T, Fault> {
    unsafe { p.as_mut() }.ok_or_else(|| input(format!("{what} is NULL")))
}

/// `len` values at `p`; NULL is allowed only for none.
unsafe fn slice<'a, T>(p: *const T, len: usize, what: &str) -> Result<&'a [T], Fault> {
    if len == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err(input(format!("{what} is NULL with a length of {len}")));
    }
    if len
        .checked_mul(std::mem::size_of::<T>())
        .is_none_or(|b| b > isize::MAX as usize)
    {
        return Err(input(format!(
            "{what}: a length of {len} is past any buffer"
        )));
    }
    Ok(std::slice::from_raw_parts(p, len))
}

unsafe fn text<'a>(p: *const c_char, what: &str) -> Result<&'a str, Fault> {
    if p.is_null() {
        return Err(input(format!("{what} is NULL")));
    }
    CStr::from_ptr(p)
        .to_str()
        .map_err(|_| input(format!("{what} is not UTF-8")))
}

/// `bytes` into the caller's buffer: `*out_len` always gets the size; `out` NULL asks for the
/// size only; a buffer too small is refused and left untouched.
unsafe fn copy_out(
    bytes: &[u8],
    out: *mut u8,
    capacity: usize,
    out_len: *mut usize,
    what: &str,
) -> Result<(), Fault> {
    let needed = check_room(bytes.len(), out, capacity, out_len, what)?;
    if !out.is_null() {
        std::ptr::copy_nonoverlapping(bytes.as_ptr(), out, needed);
    }
    Ok(())
}

/// `*out_len = needed`, and whether a non-NULL `out` of `capacity` bytes holds it.
fn check_room(
    needed: usize,
    out: *mut u8,
    capacity: usize,
    out_len: *mut usize,
    what: &str,
) -> Result<usize, Fault> {
    *out_ptr(out_len, "out_len")? = needed;
    if !out.is_null() && capacity < needed {
        return Err(fault(
            CBM_ERR_BUFFER_TOO_SMALL,
            format!("{what} needs {needed} bytes, the buffer holds {capacity}"),
        ));
    }
    Ok(needed)
}

/// A path that cannot be opened is CBM_ERR_IO (what else is wrong with it, the reader says).
fn readable(path: &str, what: &str) -> Result<(), Fault> {
    std::fs::metadata(path)
        .map(drop)
        .map_err(|e| fault(CBM_ERR_IO, format!("{what} {path} cannot be read: {e}")))
}

fn encoding(code: u32) -> Result<Encoding, Fault> {
    u8::try_from(code)
        .ok()
        .and_then(Encoding::from_code)
        .ok_or_else(|| {
            input(format!(
                "encoding {code}: CBM_ENCODING_F32 (0), CBM_ENCODING_F16 (1) or CBM_ENCODING_INT8 (2)"
            ))
        })
}

/// One vehicle's cameras as the engine takes them (row-major matrices).
unsafe fn cameras(c: &cbm_cameras) -> Result<Cameras, Fault> {
    let (m, h, w) = (c.cameras as usize, c.height as usize, c.width as usize);
    let side = cobevmoe::scene::MAX_IMAGE_SIDE;
    // Bounded before any length is formed from them (and before Cameras::check words it).
    if m == 0 || m > 64 || h == 0 || w == 0 || h > side || w > side {
        return Err(input(format!(
            "cameras: {m} of {h} x {w}: 1 to 64 cameras, sides 1..={side}"
        )));
    }
    let images = slice(c.images, m * h * w * 3, "cameras' images")?.to_vec();
    let k = slice(c.intrinsics, m * 9, "cameras' intrinsics")?;
    let e = slice(c.extrinsics, m * 16, "cameras' extrinsics")?;
    Ok(Cameras {
        images,
        shape: [1, m, h, w],
        intrinsics: k.chunks_exact(9).map(Matrix3::from_row_slice).collect(),
        extrinsics: e.chunks_exact(16).map(Matrix4::from_row_slice).collect(),
    })
}

fn receipt_code(o: &Outcome) -> (i32, i32) {
    match o {
        Outcome::Fused { slot } => (CBM_FUSED, *slot as i32),
        Outcome::Refused(r) => (
            match r {
                Refusal::Malformed(_) => CBM_REFUSED_MALFORMED,
                Refusal::Fingerprint { .. } => CBM_REFUSED_FINGERPRINT,
                Refusal::Shape { .. } => CBM_REFUSED_SHAPE,
                Refusal::Stale { .. } => CBM_REFUSED_STALE,
                Refusal::Future { .. } => CBM_REFUSED_FUTURE,
                Refusal::DuplicateAgent { .. } => CBM_REFUSED_DUPLICATE_AGENT,
            },
            -1,
        ),
        Outcome::Dropped(d) => (
            match d {
                DropReason::OutOfRange { .. } => CBM_DROPPED_OUT_OF_RANGE,
                DropReason::TooManyAgents { .. } => CBM_DROPPED_TOO_MANY_AGENTS,
                DropReason::Tilted { .. } => CBM_DROPPED_TILTED,
            },
            -1,
        ),
        // `run_with_messages` settles every accepted message as fused or dropped.
        Outcome::Accepted { .. } => unreachable!("a receipt left unsettled by its frame"),
    }
}

/// The header's `CBM_ABI_VERSION` that this library was built with.
#[no_mangle]
pub extern "C" fn cbm_abi_version() -> u32 {
    CBM_ABI_VERSION
}

/// The message of the last call on this thread ("" when it succeeded).
#[no_mangle]
pub extern "C" fn cbm_last_error() -> *const c_char {
    // Valid until the next call on this thread: the thread's string is replaced, not freed,
    // by this call.
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

#[no_mangle]
pub unsafe extern "C" fn cbm_engine_create(
    weights_path: *const c_char,
    adapter: *const c_char,
    out: *mut *mut cbm_engine,
) -> cbm_status {
    guard(|| {
        let out = out_ptr(out, "out (the engine's handle)")?;
        *out = std::ptr::null_mut();
        let path = text(weights_path, "the weights path")?;
        let choice = if adapter.is_null() {
            AdapterChoice::Auto
        } else {
            AdapterChoice::parse(text(adapter, "the adapter")?)
        };
        // The file first: a wrong path fails before a device is opened, as CBM_ERR_IO (the
        // library words it as a weights-file fault).
        readable(path, "the weights file")?;
        let weights = Weights::open(path)?;
        let ctx = Arc::new(GpuContext::new(choice)?);
        let engine = Engine::new(ctx, &weights)?;
        *out = Box::into_raw(Box::new(cbm_engine {
            engine,
            poisoned: false,
        }));
        Ok(())
    })
}

/// Drop a handle made by `Box::into_raw` (the destroy calls); NULL is a no-op.
unsafe fn free<T>(handle: *mut T) {
    if !handle.is_null() {
        drop(Box::from_raw(handle));
    }
}

#[no_mangle]
pub unsafe extern "C" fn cbm_engine_destroy(engine: *mut cbm_engine) {
    guard(|| {
        free(engine);
        Ok(())
    });
}

#[no_mangle]
pub unsafe extern "C" fn cbm_engine_info(
    engine: *const cbm_engine,
    out: *mut cbm_model_info,
) -> cbm_status {
    guard(|| {
        let h = engine.as_ref().ok_or_else(|| input("the engine is NULL"))?;
        let out = out_ptr(out, "out (the model info)")?;
        let e = &h.engine;
        let c = e.config();
        *out = cbm_model_info {
            slots: c.slots() as u32,
            channels: c.channels() as u32,
            height: c.height() as u32,
            width: c.width() as u32,
            heads: c.heads_classes().len() as u32,
            class_map_size: c.output_size().unwrap_or(0) as u32,
            fingerprint: e.fingerprint(),
        };
        Ok(())
    })
}

#[no_mangle]
pub unsafe extern "C" fn cbm_engine_head(
    engine: *const cbm_engine,
    head: u32,
    out: *mut cbm_head_info,
) -> cbm_status {
    guard(|| {
        let h = engine.as_ref().ok_or_else(|| input("the engine is NULL"))?;
        let out = out_ptr(out, "out (the head info)")?;
        let c = h.engine.config();
        let heads = c.heads_classes();
        let &(name, classes) = heads
            .get(head as usize)
            .ok_or_else(|| input(format!("head {head}: the model has {} heads", heads.len())))?;
        *out = cbm_head_info {
            // The names are static strings; C needs them NUL-terminated.
            name: match name {
                "dynamic" => c"dynamic".as_ptr(),
                "static" => c"static".as_ptr(),
                _ => c"head".as_ptr(),
            },
            classes: classes as u32,
            size: c.output_size().unwrap_or(0) as u32,
        };
        Ok(())
    })
}

/// The encoding a message call asks for, once its output buffer has room for the model's
/// message (`out_len` set either way); `None` for a size query (`out` NULL).
fn message_room(
    engine: &Engine,
    encoding_code: u32,
    out: *mut u8,
    capacity: usize,
    out_len: *mut usize,
) -> Result<Option<Encoding>, Fault> {
    let enc = encoding(encoding_code)?;
    let needed = enc
        .message_bytes(engine.map_shape())
        .ok_or_else(|| input("the model's map cannot be sent in one message"))?;
    check_room(needed, out, capacity, out_len, "the message")?;
    Ok((!out.is_null()).then_some(enc))
}

#[no_mangle]
pub unsafe extern "C" fn cbm_encode_message(
    engine: *mut cbm_engine,
    cams: *const cbm_cameras,
    agent_id: u32,
    pose: *const f64,
    timestamp_us: i64,
    encoding_code: u32,
    out: *mut u8,
    capacity: usize,
    out_len: *mut usize,
) -> cbm_status {
    guard(|| {
        let h = engine_mut(engine)?;
        // The size is known before any GPU work: a size query or a small buffer costs none.
        let Some(enc) = message_room(&h.engine, encoding_code, out, capacity, out_len)? else {
            return Ok(());
        };
        let cams = cameras(cams.as_ref().ok_or_else(|| input("the cameras are NULL"))?)?;
        let pose: [f64; 6] = slice(pose, 6, "the pose")?.try_into().unwrap();
        let bytes = on_engine(h, |e| {
            let msgs = e.encode_messages(&cams, &[agent_id], &[pose], timestamp_us, enc)?;
            Ok(msgs[0].to_bytes().map_err(Error::from)?)
        })?;
        copy_out(&bytes, out, capacity, out_len, "the message")
    })
}

#[no_mangle]
pub unsafe extern "C" fn cbm_message_from_map(
    engine: *const cbm_engine,
    map: *const f32,
    map_len: usize,
    agent_id: u32,
    pose: *const f64,
    timestamp_us: i64,
    encoding_code: u32,
    out: *mut u8,
    capacity: usize,
    out_len: *mut usize,
) -> cbm_status {
    guard(|| {
        let h = engine.as_ref().ok_or_else(|| input("the engine is NULL"))?;
        let Some(enc) = message_room(&h.engine, encoding_code, out, capacity, out_len)? else {
            return Ok(());
        };
        let map = slice(map, map_len, "the map")?;
        let pose: [f64; 6] = slice(pose, 6, "the pose")?.try_into().unwrap();
        let msg = h.engine.message(agent_id, pose, timestamp_us, map, enc)?;
        let bytes = msg.to_bytes().map_err(Error::from)?;
        copy_out(&bytes, out, capacity, out_len, "the message")
    })
}

#[no_mangle]
pub unsafe extern "C" fn cbm_run_frame(
    engine: *mut cbm_engine,
    ego: *const cbm_ego,
    messages: *const cbm_message,
    message_count: usize,
    max_age_us: i64,
    out: *mut *mut cbm_frame,
) -> cbm_status {
    guard(|| {
        let out = out_ptr(out, "out (the frame's handle)")?;
        *out = std::ptr::null_mut();
        let h = engine_mut(engine)?;
        let ego = ego.as_ref().ok_or_else(|| input("the ego is NULL"))?;
        let own_cameras;
        let input_of_ego = match (ego.map.is_null(), ego.cameras.is_null()) {
            (false, true) => EgoInput::Map(slice(ego.map, ego.map_len, "the ego's map")?),
            (true, false) => {
                own_cameras = cameras(&*ego.cameras)?;
                EgoInput::Cameras(&own_cameras)
            }
            _ => return Err(input(
                "the ego gives its map or its cameras: exactly one of map and cameras is non-NULL",
            )),
        };
        let list = slice(messages, message_count, "the messages")?;
        let views = list
            .iter()
            .enumerate()
            .map(|(i, m)| slice(m.data, m.len, &format!("message {i}'s data")))
            .collect::<Result<Vec<_>, _>>()?;
        let me = Ego {
            agent_id: ego.agent_id,
            pose: ego.pose,
            time_us: ego.time_us,
            input: input_of_ego,
        };
        let options = MessageOptions {
            max_age_us,
            ..Default::default()
        };
        let (frame, receipts) = on_engine(h, |e| Ok(e.run_with_messages(&me, &views, options)?))?;
        let mut texts = Vec::with_capacity(receipts.len());
        let mut list = Vec::with_capacity(receipts.len());
        for r in &receipts {
            let (outcome, slot) = receipt_code(&r.outcome);
            let text = CString::new(r.outcome.to_string().replace('\0', "\\0")).unwrap_or_default();
            list.push(cbm_receipt {
                outcome,
                slot,
                has_agent_id: r.agent_id.is_some() as i32,
                agent_id: r.agent_id.unwrap_or(0),
                // The CString's heap bytes stay put when `texts` moves into the frame.
                text: text.as_ptr(),
            });
            texts.push(text);
        }
        let heads = frame
            .segmentation
            .into_iter()
            .map(|s| (CString::new(s.name).unwrap_or_default(), s))
            .collect();
        *out = Box::into_raw(Box::new(cbm_frame {
            heads,
            receipts: list,
            _texts: texts,
            slots_used: frame.kept.len() as u32,
        }));
        Ok(())
    })
}

#[no_mangle]
pub unsafe extern "C" fn cbm_frame_destroy(frame: *mut cbm_frame) {
    guard(|| {
        free(frame);
        Ok(())
    });
}

unsafe fn frame_ref<'a>(p: *const cbm_frame) -> Result<&'a cbm_frame, Fault> {
    p.as_ref().ok_or_else(|| input("the frame is NULL"))
}

#[no_mangle]
pub unsafe extern "C" fn cbm_frame_info(
    frame: *const cbm_frame,
    out: *mut cbm_frame_summary,
) -> cbm_status {
    guard(|| {
        let f = frame_ref(frame)?;
        *out_ptr(out, "out (the frame info)")? = cbm_frame_summary {
            heads: f.heads.len() as u32,
            receipts: f.receipts.len() as u32,
            slots_used: f.slots_used,
        };
        Ok(())
    })
}

#[no_mangle]
pub unsafe extern "C" fn cbm_frame_receipt(
    frame: *const cbm_frame,
    index: usize,
    out: *mut cbm_receipt,
) -> cbm_status {
    guard(|| {
        let f = frame_ref(frame)?;
        let out = out_ptr(out, "out (the receipt)")?;
        *out = *f.receipts.get(index).ok_or_else(|| {
            input(format!(
                "receipt {index}: the frame has {} (one per message given)",
                f.receipts.len()
            ))
        })?;
        Ok(())
    })
}

#[no_mangle]
pub unsafe extern "C" fn cbm_frame_class_map(
    frame: *const cbm_frame,
    head: u32,
    out: *mut u8,
    capacity: usize,
    out_len: *mut usize,
) -> cbm_status {
    guard(|| {
        let f = frame_ref(frame)?;
        let (_, s) = f.heads.get(head as usize).ok_or_else(|| {
            input(format!(
                "head {head}: the frame has {} heads",
                f.heads.len()
            ))
        })?;
        copy_out(&s.map, out, capacity, out_len, "the class map")
    })
}

#[no_mangle]
pub unsafe extern "C" fn cbm_scene_open(
    path: *const c_char,
    out: *mut *mut cbm_scene,
) -> cbm_status {
    guard(|| {
        let out = out_ptr(out, "out (the scene's handle)")?;
        *out = std::ptr::null_mut();
        let path = text(path, "the scene path")?;
        readable(path, "the scene file")?;
        let scene = Scene::open(path)?;
        *out = Box::into_raw(Box::new(cbm_scene { scene }));
        Ok(())
    })
}

#[no_mangle]
pub unsafe extern "C" fn cbm_scene_destroy(scene: *mut cbm_scene) {
    guard(|| {
        free(scene);
        Ok(())
    });
}

#[no_mangle]
pub unsafe extern "C" fn cbm_scene_agents(scene: *const cbm_scene, out: *mut u32) -> cbm_status {
    guard(|| {
        let s = scene.as_ref().ok_or_else(|| input("the scene is NULL"))?;
        *out_ptr(out, "out (the agent count)")? = s.scene.agents() as u32;
        Ok(())
    })
}

#[no_mangle]
pub unsafe extern "C" fn cbm_scene_agent(
    scene: *const cbm_scene,
    index: u32,
    out: *mut cbm_agent,
) -> cbm_status {
    guard(|| {
        let s = &scene
            .as_ref()
            .ok_or_else(|| input("the scene is NULL"))?
            .scene;
        let out = out_ptr(out, "out (the agent)")?;
        let n = s.agents();
        let i = index as usize;
        if i >= n {
            return Err(input(format!("agent {index}: the scene has {n}")));
        }
        if s.features.is_empty() {
            return Err(input(
                "the scene gives cameras or points, not BEV maps: open a features scene",
            ));
        }
        let Placement::Poses(poses) = &s.placement else {
            return Err(input(
                "the scene places its agents by transforms: a message carries a pose",
            ));
        };
        let per = s.features.len() / n;
        let map = &s.features[i * per..(i + 1) * per];
        *out = cbm_agent {
            map: map.as_ptr(),
            map_len: per,
            pose: poses[i],
        };
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn last_error() -> String {
        unsafe { CStr::from_ptr(cbm_last_error()) }
            .to_str()
            .unwrap()
            .to_string()
    }

    /// The wrapper every entry point runs in turns a panic into a status and a message;
    /// nothing in the library panics on purpose, so the guard is driven directly.
    #[test]
    fn a_panic_becomes_cbm_err_panic_with_its_message() {
        let status = guard(|| panic!("deliberately, in a test"));
        assert_eq!(status, CBM_ERR_PANIC);
        let msg = last_error();
        assert!(msg.contains("deliberately, in a test"), "{msg}");
        assert!(msg.contains("Rust panic"), "{msg}");
        // The next successful call clears it.
        assert_eq!(guard(|| Ok(())), CBM_OK);
        assert_eq!(last_error(), "");
    }
}
