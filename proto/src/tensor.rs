//! Packing of f32 arrays (little-endian) and flag arrays (one byte each).

use crate::v1::Tensor;

impl Tensor {
    /// A tensor of `shape` holding `values` (row-major).
    pub fn from_f32(shape: &[usize], values: &[f32]) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), values.len());
        let mut data = Vec::with_capacity(values.len() * 4);
        for v in values {
            data.extend_from_slice(&v.to_le_bytes());
        }
        Self {
            shape: shape.iter().map(|&d| d as u32).collect(),
            data,
        }
    }

    /// Number of elements its shape declares.
    pub fn numel(&self) -> usize {
        self.shape.iter().map(|&d| d as usize).product()
    }

    /// The values, or `None` if the byte length does not match the shape.
    pub fn to_f32(&self) -> Option<Vec<f32>> {
        if self.data.len() != self.numel() * 4 {
            return None;
        }
        Some(
            self.data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        )
    }
}

/// Flags as bytes.
pub fn flags(values: &[bool]) -> Vec<u8> {
    values.iter().map(|&b| u8::from(b)).collect()
}

/// Bytes as flags, or `None` if a byte is neither 0 nor 1.
pub fn unflags(bytes: &[u8]) -> Option<Vec<bool>> {
    bytes
        .iter()
        .map(|&b| match b {
            0 => Some(false),
            1 => Some(true),
            _ => None,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roundtrip_is_exact() {
        let v = [1.5f32, -0.0, f32::MIN_POSITIVE, 3.25e7, -7.0, 0.1];
        let t = Tensor::from_f32(&[2, 3], &v);
        assert_eq!(t.data.len(), 24);
        let back = t.to_f32().expect("sizes match");
        assert_eq!(
            back.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
            v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
        );
    }

    #[test]
    fn wrong_length_is_refused() {
        let mut t = Tensor::from_f32(&[3], &[1.0, 2.0, 3.0]);
        t.data.pop();
        assert!(t.to_f32().is_none());
        assert_eq!(unflags(&[0, 1, 2]), None);
        assert_eq!(unflags(&[0, 1]), Some(vec![false, true]));
    }
}
