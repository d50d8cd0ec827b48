//! The message one vehicle sends another each frame (docs/message-format.md): its BEV map in
//! f32, f16 or int8 (per-channel scale and zero point), its pose, a timestamp, its agent id and
//! the fingerprint of the model that made the map. Host code only: the bytes, their checks, and
//! the checks on receipt (model, shape, age, duplicate ids) that need no GPU.

use crate::pose::{MAX_DEGREES, MAX_METRES};
use crate::tensor::MAX_FEATURE;

/// The first four bytes of every message.
pub const MAGIC: [u8; 4] = *b"CBVM";
/// The one layout this reader knows; any change to the layout takes a new number.
pub const FORMAT_VERSION: u16 = 1;
/// Bytes before the map: magic, version, encoding, sizes, id, time, fingerprint, pose.
pub const HEADER_BYTES: usize = 96;
/// The CRC-32 after the map.
pub const TRAILER_BYTES: usize = 4;
/// The largest message read or written (an OPV2V-size map, [128, 32, 32], is 0.5 MB in f32).
pub const MAX_MESSAGE_BYTES: usize = 256 << 20;
/// How old a message may be against the ego's frame time, by default: 100 ms.
pub const DEFAULT_MAX_AGE_US: i64 = 100_000;

/// How the map's values travel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Encoding {
    /// IEEE binary32, as the engine computes.
    F32,
    /// IEEE binary16, rounded to nearest, ties to even.
    F16,
    /// One byte a value, with a scale and a zero point per channel (docs/message-format.md).
    Int8,
}

impl Encoding {
    pub const ALL: [Encoding; 3] = [Encoding::F32, Encoding::F16, Encoding::Int8];

    /// The byte the header stores.
    pub fn code(self) -> u8 {
        match self {
            Encoding::F32 => 0,
            Encoding::F16 => 1,
            Encoding::Int8 => 2,
        }
    }

    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|e| e.code() == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            Encoding::F32 => "f32",
            Encoding::F16 => "f16",
            Encoding::Int8 => "int8",
        }
    }

    /// Payload bytes of a [C, H, W] map (int8: C scales, C zero points, then the values);
    /// `None` beyond usize.
    pub fn payload_bytes(self, [c, h, w]: [usize; 3]) -> Option<usize> {
        let n = c.checked_mul(h)?.checked_mul(w)?;
        match self {
            Encoding::F32 => n.checked_mul(4),
            Encoding::F16 => n.checked_mul(2),
            Encoding::Int8 => n.checked_add(c.checked_mul(5)?),
        }
    }

    /// The whole message's size for a [C, H, W] map.
    pub fn message_bytes(self, shape: [usize; 3]) -> Option<usize> {
        self.payload_bytes(shape)?
            .checked_add(HEADER_BYTES + TRAILER_BYTES)
    }
}

impl std::fmt::Display for Encoding {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Encoding {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| format!("'{s}': the message encodings are f32, f16 and int8"))
    }
}

/// The map as it travels.
#[derive(Clone, Debug, PartialEq)]
pub enum MapData {
    F32(Vec<f32>),
    F16(Vec<half::f16>),
    /// Per channel `scale` and `zero_point`; `values` [C, H, W]; a value is
    /// `(q - zero_point) * scale`.
    Int8 {
        scale: Vec<f32>,
        zero_point: Vec<i8>,
        values: Vec<i8>,
    },
}

impl MapData {
    pub fn encoding(&self) -> Encoding {
        match self {
            MapData::F32(_) => Encoding::F32,
            MapData::F16(_) => Encoding::F16,
            MapData::Int8 { .. } => Encoding::Int8,
        }
    }
}

/// What is wrong with a message's bytes (or with a map that cannot be sent): each fault its own
/// variant, each naming what it found.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum MessageError {
    #[error("truncated: {have} bytes, {need} needed ({what})")]
    Truncated {
        have: usize,
        need: usize,
        what: &'static str,
    },
    #[error(
        "{have} bytes, {extra} past the end of the message its header describes ({want} bytes)"
    )]
    TrailingBytes {
        have: usize,
        want: usize,
        extra: usize,
    },
    #[error("not a cobevmoe message: it starts with {found:02x?}, not \"CBVM\"")]
    Magic { found: [u8; 4] },
    #[error("message format version {found}; this reader knows version {FORMAT_VERSION} only")]
    Version { found: u16 },
    #[error("unknown map encoding {code} (0 f32, 1 f16, 2 int8)")]
    Encoding { code: u8 },
    #[error("header: {0}")]
    Header(String),
    #[error("checksum: the message's CRC-32 is {stored:08x}, its bytes give {computed:08x} (corrupted in transit)")]
    Checksum { stored: u32, computed: u32 },
    #[error("pose: {0}")]
    Pose(String),
    #[error("the map holds a non-finite value at channel {channel}, cell {cell}")]
    NonFinite { channel: usize, cell: usize },
    #[error("the map holds {value:e} at channel {channel}, cell {cell}: beyond the supported magnitude {MAX_FEATURE:e}")]
    Magnitude {
        channel: usize,
        cell: usize,
        value: f32,
    },
    #[error("int8 scale of channel {channel} is {value:e}: a scale must be finite and positive")]
    Scale { channel: usize, value: f32 },
    #[error("int8 channel {channel} decodes to {value:e}: beyond the supported magnitude {MAX_FEATURE:e}")]
    ScaleRange { channel: usize, value: f32 },
    /// The sending side: a map that this encoding cannot carry.
    #[error("cannot encode: {0}")]
    Unencodable(String),
}

/// One vehicle's message of one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    pub agent_id: u32,
    /// Microseconds on the clock the vehicles share (GNSS or PTP time; any epoch they agree on).
    pub timestamp_us: i64,
    /// `[x, y, z, roll, yaw, pitch]`, metres and degrees in the world frame: the scene
    /// format's pose (docs/scene-format.md).
    pub pose: [f64; 6],
    /// FNV-1a 64 of the weights file that made the map (`ModelIdentity::fingerprint`).
    pub fingerprint: u64,
    /// [C, H, W] of the map.
    pub shape: [usize; 3],
    pub map: MapData,
}

impl Message {
    /// A message of `map` [C, H, W] (f32 as computed) in `encoding`. Refuses a map of another
    /// length than its shape, non-finite or beyond [`MAX_FEATURE`] values, values beyond f16's
    /// range for f16, and a pose the receiver would refuse.
    #[allow(clippy::too_many_arguments)]
    pub fn encode(
        agent_id: u32,
        timestamp_us: i64,
        pose: [f64; 6],
        fingerprint: u64,
        shape: [usize; 3],
        map: &[f32],
        encoding: Encoding,
    ) -> Result<Message, MessageError> {
        let [c, h, w] = shape;
        let n = encoding
            .message_bytes(shape)
            .filter(|&b| b <= MAX_MESSAGE_BYTES && c * h * w > 0);
        if n.is_none() {
            return Err(MessageError::Unencodable(format!(
                "a [{c}, {h}, {w}] map: each size at least 1, the message at most {MAX_MESSAGE_BYTES} bytes"
            )));
        }
        if map.len() != c * h * w {
            return Err(MessageError::Unencodable(format!(
                "the map holds {} values, [{c}, {h}, {w}] is {}",
                map.len(),
                c * h * w
            )));
        }
        check_values(map, h * w).map_err(|e| MessageError::Unencodable(e.to_string()))?;
        let data = match encoding {
            Encoding::F32 => MapData::F32(map.to_vec()),
            Encoding::F16 => {
                let v: Vec<half::f16> = map.iter().map(|&x| half::f16::from_f32(x)).collect();
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return Err(MessageError::Unencodable(format!(
                        "{:e} at channel {}, cell {} is beyond f16's range (65504): send f32",
                        map[i],
                        i / (h * w),
                        i % (h * w)
                    )));
                }
                MapData::F16(v)
            }
            Encoding::Int8 => quantise(map, c),
        };
        let m = Message {
            agent_id,
            timestamp_us,
            pose,
            fingerprint,
            shape,
            map: data,
        };
        m.check()?;
        Ok(m)
    }

    pub fn encoding(&self) -> Encoding {
        self.map.encoding()
    }

    /// The map as f32 [C, H, W], as the receiver fuses it.
    pub fn map_f32(&self) -> Vec<f32> {
        match &self.map {
            MapData::F32(v) => v.clone(),
            MapData::F16(v) => v.iter().map(|x| x.to_f32()).collect(),
            MapData::Int8 {
                scale,
                zero_point,
                values,
            } => {
                let hw = self.shape[1] * self.shape[2];
                values
                    .iter()
                    .enumerate()
                    .map(|(i, &q)| dequantise(q, scale[i / hw], zero_point[i / hw]))
                    .collect()
            }
        }
    }

    /// The message's bytes (docs/message-format.md). Refuses a message that
    /// [`Message::from_bytes`] would refuse, so nothing a receiver cannot read is sent.
    pub fn to_bytes(&self) -> Result<Vec<u8>, MessageError> {
        self.check()?;
        let encoding = self.encoding();
        let payload = encoding.payload_bytes(self.shape).expect("checked");
        let mut b = Vec::with_capacity(HEADER_BYTES + payload + TRAILER_BYTES);
        b.extend_from_slice(&MAGIC);
        b.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        b.push(encoding.code());
        b.push(0);
        b.extend_from_slice(&self.agent_id.to_le_bytes());
        for s in self.shape {
            b.extend_from_slice(&(s as u32).to_le_bytes());
        }
        b.extend_from_slice(&self.timestamp_us.to_le_bytes());
        b.extend_from_slice(&self.fingerprint.to_le_bytes());
        for p in self.pose {
            b.extend_from_slice(&p.to_le_bytes());
        }
        b.extend_from_slice(&(payload as u64).to_le_bytes());
        debug_assert_eq!(b.len(), HEADER_BYTES);
        match &self.map {
            MapData::F32(v) => v.iter().for_each(|x| b.extend_from_slice(&x.to_le_bytes())),
            MapData::F16(v) => v.iter().for_each(|x| b.extend_from_slice(&x.to_le_bytes())),
            MapData::Int8 {
                scale,
                zero_point,
                values,
            } => {
                scale
                    .iter()
                    .for_each(|x| b.extend_from_slice(&x.to_le_bytes()));
                b.extend(zero_point.iter().map(|&z| z as u8));
                b.extend(values.iter().map(|&q| q as u8));
            }
        }
        let crc = crc32(&b);
        b.extend_from_slice(&crc.to_le_bytes());
        Ok(b)
    }

    /// A message from its bytes, every check of docs/message-format.md in its order: size,
    /// magic, version, header, exact size, checksum, pose, values. Nothing here knows the
    /// receiver's model or clock: see [`receive`].
    pub fn from_bytes(bytes: &[u8]) -> Result<Message, MessageError> {
        let have = bytes.len();
        if have < 6 {
            return Err(MessageError::Truncated {
                have,
                need: 6,
                what: "the magic and version",
            });
        }
        let magic: [u8; 4] = bytes[..4].try_into().unwrap();
        if magic != MAGIC {
            return Err(MessageError::Magic { found: magic });
        }
        // The version before any size: another version's layout may differ from here on.
        let version = u16::from_le_bytes([bytes[4], bytes[5]]);
        if version != FORMAT_VERSION {
            return Err(MessageError::Version { found: version });
        }
        if have < HEADER_BYTES {
            return Err(MessageError::Truncated {
                have,
                need: HEADER_BYTES,
                what: "the header",
            });
        }
        let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
        let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().unwrap());
        let encoding =
            Encoding::from_code(bytes[6]).ok_or(MessageError::Encoding { code: bytes[6] })?;
        if bytes[7] != 0 {
            return Err(MessageError::Header(format!(
                "the reserved byte 7 is {}, it must be 0",
                bytes[7]
            )));
        }
        let agent_id = u32_at(8);
        let shape = [
            u32_at(12) as usize,
            u32_at(16) as usize,
            u32_at(20) as usize,
        ];
        let timestamp_us = u64_at(24) as i64;
        let fingerprint = u64_at(32);
        let mut pose = [0.0f64; 6];
        for (k, p) in pose.iter_mut().enumerate() {
            *p = f64::from_bits(u64_at(40 + 8 * k));
        }
        let claimed = u64_at(88);
        let [c, h, w] = shape;
        if c == 0 || h == 0 || w == 0 {
            return Err(MessageError::Header(format!(
                "the map is [{c}, {h}, {w}]: every size must be at least 1"
            )));
        }
        let payload = encoding
            .payload_bytes(shape)
            .filter(|&p| p <= MAX_MESSAGE_BYTES);
        let Some(payload) = payload else {
            return Err(MessageError::Header(format!(
                "a [{c}, {h}, {w}] {encoding} map is beyond the {MAX_MESSAGE_BYTES} bytes a message may hold"
            )));
        };
        if claimed != payload as u64 {
            return Err(MessageError::Header(format!(
                "the header says {claimed} map bytes, a [{c}, {h}, {w}] {encoding} map is {payload}"
            )));
        }
        let want = HEADER_BYTES + payload + TRAILER_BYTES;
        if have < want {
            return Err(MessageError::Truncated {
                have,
                need: want,
                what: "the map and checksum its header describes",
            });
        }
        if have > want {
            return Err(MessageError::TrailingBytes {
                have,
                want,
                extra: have - want,
            });
        }
        let stored = u32::from_le_bytes(bytes[want - 4..].try_into().unwrap());
        let computed = crc32(&bytes[..want - 4]);
        if stored != computed {
            return Err(MessageError::Checksum { stored, computed });
        }
        let body = &bytes[HEADER_BYTES..want - 4];
        let n = c * h * w;
        let map = match encoding {
            Encoding::F32 => MapData::F32(
                body.chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                    .collect(),
            ),
            Encoding::F16 => MapData::F16(
                body.chunks_exact(2)
                    .map(|b| half::f16::from_le_bytes([b[0], b[1]]))
                    .collect(),
            ),
            Encoding::Int8 => {
                let (scales, rest) = body.split_at(4 * c);
                let (zeros, values) = rest.split_at(c);
                debug_assert_eq!(values.len(), n);
                MapData::Int8 {
                    scale: scales
                        .chunks_exact(4)
                        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                        .collect(),
                    zero_point: zeros.iter().map(|&z| z as i8).collect(),
                    values: values.iter().map(|&q| q as i8).collect(),
                }
            }
        };
        let m = Message {
            agent_id,
            timestamp_us,
            pose,
            fingerprint,
            shape,
            map,
        };
        m.check()?;
        Ok(m)
    }

    /// Pose, sizes and values as the receiver needs them (the bytes' layout is checked by
    /// `from_bytes`).
    fn check(&self) -> Result<(), MessageError> {
        if let Some(k) = self.pose.iter().position(|v| !v.is_finite()) {
            return Err(MessageError::Pose(format!(
                "{} is {} (NaN or infinite)",
                POSE_NAMES[k], self.pose[k]
            )));
        }
        if let Some(k) = self.pose[..3].iter().position(|v| v.abs() > MAX_METRES) {
            return Err(MessageError::Pose(format!(
                "{} is {:e} m, beyond {MAX_METRES:e} m",
                POSE_NAMES[k], self.pose[k]
            )));
        }
        if let Some(k) = self.pose[3..].iter().position(|v| v.abs() > MAX_DEGREES) {
            return Err(MessageError::Pose(format!(
                "{} is {:e} degrees, beyond {MAX_DEGREES:e}",
                POSE_NAMES[k + 3],
                self.pose[k + 3]
            )));
        }
        let [c, h, w] = self.shape;
        let fits = self
            .encoding()
            .message_bytes(self.shape)
            .is_some_and(|b| b <= MAX_MESSAGE_BYTES);
        if c * h * w == 0 || !fits || u32::try_from(c.max(h).max(w)).is_err() {
            return Err(MessageError::Header(format!(
                "the map is [{c}, {h}, {w}]: every size 1..2^32, the message at most {MAX_MESSAGE_BYTES} bytes"
            )));
        }
        let n = c * h * w;
        let lengths = match &self.map {
            MapData::F32(v) => vec![v.len()],
            MapData::F16(v) => vec![v.len()],
            MapData::Int8 {
                scale,
                zero_point,
                values,
            } => vec![values.len(), scale.len() * h * w, zero_point.len() * h * w],
        };
        if lengths.iter().any(|&l| l != n) {
            return Err(MessageError::Header(format!(
                "the map's data do not match its shape [{c}, {h}, {w}]"
            )));
        }
        match &self.map {
            MapData::F32(v) => check_values(v, h * w),
            MapData::F16(v) => {
                let wide: Vec<f32> = v.iter().map(|x| x.to_f32()).collect();
                check_values(&wide, h * w)
            }
            MapData::Int8 {
                scale, zero_point, ..
            } => {
                for (channel, (&s, &z)) in scale.iter().zip(zero_point).enumerate() {
                    if !(s.is_finite() && s > 0.0) {
                        return Err(MessageError::Scale { channel, value: s });
                    }
                    // The value farthest from zero this channel's bytes can decode to.
                    let far = dequantise(-128, s, z)
                        .abs()
                        .max(dequantise(127, s, z).abs());
                    // s is finite and positive here, so `far` is a number (infinite at worst).
                    if far > MAX_FEATURE {
                        return Err(MessageError::ScaleRange {
                            channel,
                            value: far,
                        });
                    }
                }
                Ok(())
            }
        }
    }
}

const POSE_NAMES: [&str; 6] = ["x", "y", "z", "roll", "yaw", "pitch"];

/// Every value finite and within [`MAX_FEATURE`]; `area` values a channel.
fn check_values(map: &[f32], area: usize) -> Result<(), MessageError> {
    for (i, &v) in map.iter().enumerate() {
        let (channel, cell) = (i / area, i % area);
        if !v.is_finite() {
            return Err(MessageError::NonFinite { channel, cell });
        }
        if v.abs() > MAX_FEATURE {
            return Err(MessageError::Magnitude {
                channel,
                cell,
                value: v,
            });
        }
    }
    Ok(())
}

/// Per channel: the range [lo, hi] of its values widened to hold 0 (so 0 is exact), scale
/// `s = (hi - lo) / 255`, zero point `z = rint(-128 - lo / s)` and each value
/// `q = clamp(rint(x / s) + z, -128, 127)`, all in f32, `rint` rounding half to even (C's
/// `rintf` in the default rounding mode). A channel whose range is 0 (or whose scale would
/// underflow to 0) takes s = 1, z = 0.
fn quantise(map: &[f32], channels: usize) -> MapData {
    let area = map.len() / channels;
    let mut scale = Vec::with_capacity(channels);
    let mut zero_point = Vec::with_capacity(channels);
    let mut values = Vec::with_capacity(map.len());
    for ch in map.chunks_exact(area) {
        let lo = ch.iter().fold(0.0f32, |a, &x| a.min(x));
        let hi = ch.iter().fold(0.0f32, |a, &x| a.max(x));
        let mut s = (hi - lo) / 255.0;
        let mut z = 0i32;
        if s > 0.0 {
            z = ((-128.0 - lo / s).round_ties_even() as i32).clamp(-128, 127);
        } else {
            s = 1.0;
        }
        scale.push(s);
        zero_point.push(z as i8);
        values.extend(
            ch.iter()
                .map(|&x| ((x / s).round_ties_even() as i32 + z).clamp(-128, 127) as i8),
        );
    }
    MapData::Int8 {
        scale,
        zero_point,
        values,
    }
}

/// `(q - z) * s` in f32.
fn dequantise(q: i8, s: f32, z: i8) -> f32 {
    (q as i32 - z as i32) as f32 * s
}

/// CRC-32 as zlib's `crc32` and PNG compute it (reflected polynomial 0xEDB88320, initial value
/// and final xor 0xFFFFFFFF): the message's trailer over every byte before it.
pub fn crc32(bytes: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut t = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0xedb8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            t[i] = c;
            i += 1;
        }
        t
    };
    !bytes.iter().fold(!0u32, |c, &b| {
        TABLE[((c ^ b as u32) & 0xff) as usize] ^ (c >> 8)
    })
}

/// What the receiver expects of every message: its model's fingerprint and map shape, its
/// frame time, how old a message may be, and its own agent id.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Expect {
    pub fingerprint: u64,
    pub shape: [usize; 3],
    pub ego_id: u32,
    pub ego_time_us: i64,
    /// Messages older than this (or this far ahead of the ego's clock) are dropped.
    pub max_age_us: i64,
}

/// Why a received message takes no part in the frame (besides the selection's reasons: far,
/// tilted, too many agents).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("malformed message: {0}")]
    Malformed(MessageError),
    #[error("made by another model: fingerprint {got:016x}, this model's is {want:016x}")]
    Fingerprint { got: u64, want: u64 },
    #[error("map is {got:?}, the model takes {want:?} ([C, H, W])")]
    Shape { got: [usize; 3], want: [usize; 3] },
    #[error("stale: {:.3} ms older than the ego's frame, beyond the limit of {:.3} ms", *age_us as f64 / 1e3, *limit_us as f64 / 1e3)]
    Stale { age_us: i64, limit_us: i64 },
    #[error("from the future: {:.3} ms ahead of the ego's frame, beyond the limit of {:.3} ms (the clocks disagree)", *ahead_us as f64 / 1e3, *limit_us as f64 / 1e3)]
    Future { ahead_us: i64, limit_us: i64 },
    #[error("agent id {id} again: {}", if *ego { "it is the ego's own id".to_string() } else { format!("message {} of this frame carries it already", first) })]
    DuplicateAgent { id: u32, ego: bool, first: usize },
}

/// One received message as checked: its sender (when its bytes could be read) and the message,
/// or why it was refused.
#[derive(Clone, Debug, PartialEq)]
pub struct Received {
    pub agent_id: Option<u32>,
    pub result: Result<Message, Refusal>,
}

/// Each message checked in order: its bytes, then the model's fingerprint, the map's shape, its
/// age, and its agent id against the ego's and those accepted before it (the first of two
/// messages with one id is kept). A refused message never affects the others.
pub fn receive(messages: &[&[u8]], expect: &Expect) -> Vec<Received> {
    let mut ids: Vec<(u32, usize)> = Vec::new();
    let mut out = Vec::with_capacity(messages.len());
    for (i, bytes) in messages.iter().enumerate() {
        let m = match Message::from_bytes(bytes) {
            Ok(m) => m,
            Err(e) => {
                out.push(Received {
                    agent_id: None,
                    result: Err(Refusal::Malformed(e)),
                });
                continue;
            }
        };
        let agent_id = Some(m.agent_id);
        let result = check_receipt(&m, expect, &ids).map(|()| {
            ids.push((m.agent_id, i));
            m
        });
        out.push(Received { agent_id, result });
    }
    out
}

/// A readable message against the receiver's model, clock and the ids accepted so far.
fn check_receipt(m: &Message, expect: &Expect, ids: &[(u32, usize)]) -> Result<(), Refusal> {
    if m.fingerprint != expect.fingerprint {
        return Err(Refusal::Fingerprint {
            got: m.fingerprint,
            want: expect.fingerprint,
        });
    }
    if m.shape != expect.shape {
        return Err(Refusal::Shape {
            got: m.shape,
            want: expect.shape,
        });
    }
    // In i128: two i64 clocks far apart must not overflow.
    let age = i128::from(expect.ego_time_us) - i128::from(m.timestamp_us);
    let limit = i128::from(expect.max_age_us);
    let clamp = |v: i128| v.clamp(i64::MIN as i128, i64::MAX as i128) as i64;
    if age > limit {
        return Err(Refusal::Stale {
            age_us: clamp(age),
            limit_us: expect.max_age_us,
        });
    }
    if -age > limit {
        return Err(Refusal::Future {
            ahead_us: clamp(-age),
            limit_us: expect.max_age_us,
        });
    }
    if m.agent_id == expect.ego_id {
        return Err(Refusal::DuplicateAgent {
            id: m.agent_id,
            ego: true,
            first: 0,
        });
    }
    if let Some(&(_, first)) = ids.iter().find(|(id, _)| *id == m.agent_id) {
        return Err(Refusal::DuplicateAgent {
            id: m.agent_id,
            ego: false,
            first,
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_is_zlibs() {
        // The standard check value of CRC-32/ISO-HDLC.
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
        assert_eq!(crc32(b""), 0);
    }
}
