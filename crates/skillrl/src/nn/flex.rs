//! What skillrl's own flex ops ([`super::gru_kernel`], [`super::norm_gelu`]) need: telling
//! whether a device runs on flex, and moving between flex tensors and f32 slices.

use burn::backend::DispatchDevice;
use burn::backend::flex::FlexTensor;
use burn::tensor::{Device, TensorData};

/// Whether tensors on `device` run on flex (with or without autodiff), where our ops apply.
pub fn runs_on_flex(device: &Device) -> bool {
    matches!(device.as_dispatch().clone().inner(), DispatchDevice::Flex(_))
}

/// Whether tensors on `device` run on flex without autodiff, where the host passes apply (and
/// burn's products, which they reproduce).
pub fn runs_on_flex_without_autodiff(device: &Device) -> bool {
    matches!(device.as_dispatch(), DispatchDevice::Flex(_))
}

/// `t` laid out densely from offset 0 (a copy only when it is a strided view).
pub fn dense(t: FlexTensor) -> FlexTensor {
    if t.as_slice::<f32>().is_some() { t } else { t.to_contiguous() }
}

/// The values of a [`dense`] f32 tensor.
pub fn slice(t: &FlexTensor) -> &[f32] {
    t.as_slice::<f32>().expect("skillrl's flex ops run on f32 tensors")
}

/// A flex tensor of `shape` holding `values` (row-major).
pub fn tensor(values: Vec<f32>, shape: impl Into<burn::tensor::Shape>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape.into()))
}
