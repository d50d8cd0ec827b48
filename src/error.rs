//! Library errors. Every variant names what is wrong, so a vehicle stack can log it as is.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum Error {
    #[error("no GPU adapter found{detail}. {hint}")]
    NoAdapter { detail: String, hint: String },

    #[error("could not open a device on adapter '{adapter}': {reason}")]
    DeviceRequest { adapter: String, reason: String },

    #[error("GPU error in {what}: {reason}")]
    Gpu { what: String, reason: String },

    /// A submission ran past the context's wait limit: slow, not broken (its work finishes
    /// on the GPU and the next submission runs behind it).
    #[error(
        "{what} did not finish within the wait limit of {limit_s} s (waited {waited_s:.3} s): \
         the adapter is slow or loaded rather than broken; raise the limit with --wait-limit \
         SECONDS or COBEVMOE_WAIT_LIMIT (0: no limit), or GpuContext::set_wait_limit"
    )]
    WaitLimit {
        what: String,
        limit_s: f64,
        waited_s: f64,
    },

    #[error("weights file: {0}")]
    WeightsFormat(String),

    #[error("weights file: missing tensor '{0}'")]
    MissingTensor(String),

    #[error("weights file: tensor '{name}' has shape {actual:?}, expected {expected:?}")]
    TensorShape {
        name: String,
        expected: Vec<usize>,
        actual: Vec<usize>,
    },

    #[error("weights file: tensor '{name}' has dtype {dtype}")]
    TensorDtype { name: String, dtype: String },

    #[error("weights file: tensor '{name}': {reason}")]
    TensorValue { name: String, reason: String },

    /// The input needs more than the adapter's limits hold (a buffer beyond its largest).
    #[error("adapter capacity: {0}")]
    Capacity(String),

    /// A kernel cannot be built for the shapes it was given (a model config that passed
    /// validation but that an op cannot run).
    #[error("kernel: {0}")]
    Kernel(String),

    #[error("model config: {0}")]
    Config(String),

    /// A result that is not a number (the model's arithmetic overflowed on this input): the
    /// GPU did what it was asked; nothing is returned.
    #[error("non-finite result: {0}")]
    NonFinite(String),

    #[error("scene: {0}")]
    Scene(String),

    #[error("input: {0}")]
    Input(String),

    /// A vehicle's message that cannot be sent or read (docs/message-format.md).
    #[error("message: {0}")]
    Message(#[from] crate::message::MessageError),

    /// A streamed frame's API used out of turn: a ticket received out of order or twice, more
    /// frames submitted than the stream's depth, or a whole-frame call while frames are in
    /// flight.
    #[error("stream: {0}")]
    Stream(String),

    /// An output could not be made (a picture that does not encode).
    #[error("output: {0}")]
    Output(String),

    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
