//! The precision of the GPU path, one choice for every kernel (`--gpu-precision`).
//!
//! | precision | points, flow map, lifts (`Real` in WGSL) | Gram accumulator | needs |
//! |---|---|---|---|
//! | [`Precision::F64`] | f64, the elementary functions of `shaders/math_f64.wgsl` | f64 | `SHADER_F64` |
//! | [`Precision::Df64`] | f32 (double-f32 kernels are not built yet) | double-f32 | – |
//! | [`Precision::F32`] | f32, WGSL's built-ins | f64 where the adapter has it, else double-f32 | – |
//!
//! [`GpuPrecision::Auto`] takes f64 where the adapter has `SHADER_F64` (Vulkan on NVIDIA,
//! AMD and lavapipe; DX12 on most hardware), else df64 (GL, WebGPU, Metal).

use crate::error::{Error, Result};

crate::choice! {
    /// The precision a user asks the GPU path for.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash)]
    pub enum GpuPrecision: "GPU precision" {
        /// f64 where the adapter has SHADER_F64, else df64.
        #[default]
        Auto = "auto",
        /// Every kernel in native f64 (adapters with SHADER_F64): the CPU's model.
        F64 = "f64",
        /// For adapters without f64: the Gram sums in double-f32; the points, flow map and
        /// lifts are still f32.
        Df64 = "df64",
        /// The kernels in f32 (the Gram sums in f64 where the adapter has it): for throughput
        /// comparisons, 10^7 less accurate.
        F32 = "f32",
    }
}

crate::choice! {
    /// The precision the GPU kernels run in: a [`GpuPrecision`] resolved on an adapter.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
    pub enum Precision: "GPU precision" {
        /// Native f64 in every kernel.
        F64 = "f64",
        /// f32 kernels, the Gram sums in double-f32.
        Df64 = "df64",
        /// f32 kernels, the Gram sums in f64 where the adapter has it.
        F32 = "f32",
    }
}

/// The scalar type of the kernels' states, lifts and parameters (`alias Real` in WGSL).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Real {
    F32,
    F64,
}

/// How the Gram kernel accumulates its sums.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GramPrecision {
    /// Native f64 (`SHADER_F64`).
    F64,
    /// Double-f32 (hi + lo), for adapters without f64.
    EmulatedF64,
}

impl Precision {
    /// The precision `request` gives on an adapter named `adapter` with or without
    /// `SHADER_F64`; f64 asked of an adapter without it is an error naming the alternatives.
    pub fn resolve(request: GpuPrecision, shader_f64: bool, adapter: &str) -> Result<Self> {
        match request {
            GpuPrecision::Auto if shader_f64 => Ok(Self::F64),
            GpuPrecision::Auto | GpuPrecision::Df64 => Ok(Self::Df64),
            GpuPrecision::F32 => Ok(Self::F32),
            GpuPrecision::F64 if shader_f64 => Ok(Self::F64),
            GpuPrecision::F64 => Err(Error::Unsupported {
                what: "--gpu-precision f64".into(),
                why: format!("it needs an adapter with SHADER_F64, and {adapter} has none"),
                instead: "--gpu-precision df64 (double-f32 Gram sums, f32 kernels), f32, or \
                          --device cpu for the f64 reference"
                    .into(),
            }),
        }
    }

    /// The kernels' scalar type.
    pub fn real(self) -> Real {
        match self {
            Self::F64 => Real::F64,
            Self::Df64 | Self::F32 => Real::F32,
        }
    }

    /// The Gram accumulator on an adapter with (`shader_f64`) or without native f64.
    pub fn gram(self, shader_f64: bool) -> GramPrecision {
        match self {
            Self::F64 => GramPrecision::F64,
            Self::Df64 => GramPrecision::EmulatedF64,
            Self::F32 if shader_f64 => GramPrecision::F64,
            Self::F32 => GramPrecision::EmulatedF64,
        }
    }

    /// Whether the kernels need `SHADER_F64` (the accumulator aside).
    pub fn needs_f64(self) -> bool {
        self.real() == Real::F64
    }
}

impl Real {
    /// The WGSL type.
    pub fn wgsl(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F64 => "f64",
        }
    }

    /// Bytes per value.
    pub fn bytes(self) -> u64 {
        match self {
            Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    /// `values` as the kernels read them (f32 rounds to nearest).
    pub fn encode(self, values: &[f64]) -> Vec<u8> {
        match self {
            Self::F64 => bytemuck::cast_slice(values).to_vec(),
            Self::F32 => {
                let v: Vec<f32> = values.iter().map(|&x| x as f32).collect();
                bytemuck::cast_slice(&v).to_vec()
            }
        }
    }

    /// Values the kernels wrote, as f64 (exactly).
    pub fn decode(self, bytes: &[u8]) -> Vec<f64> {
        match self {
            Self::F64 => bytemuck::pod_collect_to_vec::<u8, f64>(bytes),
            Self::F32 => bytemuck::pod_collect_to_vec::<u8, f32>(bytes)
                .into_iter()
                .map(f64::from)
                .collect(),
        }
    }

    /// `v` in this type, as the two words of a uniform field that holds one `Real` (an f32
    /// takes the first word).
    pub fn words(self, v: f64) -> [u32; 2] {
        match self {
            Self::F64 => {
                let b = v.to_bits();
                [b as u32, (b >> 32) as u32]
            }
            Self::F32 => [(v as f32).to_bits(), 0],
        }
    }

    /// A literal of `v` for generated WGSL: the shortest digits that round-trip in this
    /// type (WGSL's abstract floats then convert it exactly).
    pub fn literal(self, v: f64) -> String {
        let s = match self {
            Self::F64 => format!("{v:?}"),
            Self::F32 => format!("{:?}", v as f32),
        };
        if s.starts_with('-') {
            format!("({s})")
        } else {
            s
        }
    }
}
