//! The crate's error type. Layers and ops return `candle_core::Result` (so they compose with
//! candle and `?`); an [`NnError`] travels inside `candle_core::Error::Wrapped`.

/// What went wrong in an `nn` op or setting.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// Input shapes that the op cannot combine (wrong rank, channel counts, sizes).
    #[error("{op}: {msg}")]
    Shape { op: &'static str, msg: String },
    /// A dtype other than f32/f64, or inputs of different dtypes.
    #[error("{op}: unsupported dtype {dtype:?} (f32 and f64 only)")]
    DType {
        op: &'static str,
        dtype: candle_core::DType,
    },
    /// A tensor not on the CPU device.
    #[error("{op}: only the CPU device is supported")]
    Device { op: &'static str },
    /// An unsupported configuration (groups != 1, output padding >= stride, ...).
    #[error("{op}: unsupported configuration: {msg}")]
    Config { op: &'static str, msg: String },
    /// The global rayon thread pool could not be set to the requested size.
    #[error("cannot set the thread pool to {requested} threads: {msg}")]
    ThreadPool { requested: usize, msg: String },
    /// Image-metric inputs whose lengths do not fit: different from each other, from
    /// `side * side` (or a multiple of it for a batch), or empty.
    #[error("{op}: inputs have {a} and {b} values, expected {expected}")]
    MetricLength {
        op: &'static str,
        a: usize,
        b: usize,
        expected: String,
    },
    /// An image side smaller than the metric's window (11 for SSIM).
    #[error("{op}: image side {side} is smaller than the {min}x{min} window")]
    ImageTooSmall {
        op: &'static str,
        side: usize,
        min: usize,
    },
    /// A NaN or infinite pixel in an image-metric input (`input` is "a" or "b").
    #[error("{op}: non-finite value {value} at index {index} of input {input}")]
    NonFinite {
        op: &'static str,
        input: &'static str,
        index: usize,
        value: f32,
    },
    /// A data range (the L of SSIM and PSNR) that is not a positive finite number.
    #[error("{op}: data_range must be positive and finite, got {data_range}")]
    DataRange { op: &'static str, data_range: f64 },
}

impl From<NnError> for candle_core::Error {
    fn from(e: NnError) -> Self {
        candle_core::Error::wrap(e)
    }
}

pub(crate) fn shape_err(op: &'static str, msg: impl Into<String>) -> candle_core::Error {
    NnError::Shape {
        op,
        msg: msg.into(),
    }
    .into()
}
