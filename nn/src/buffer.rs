//! [`Buffer`]: a reusable f32 tensor whose storage only ever grows, so that the steady state
//! of a training or acting loop (same batch sizes over and over) allocates nothing.
//!
//! A buffer is scratch space, not state: cloning one gives an empty buffer. Networks are
//! cloned into every published snapshot, and the learner's buffers (sized for a 672-row
//! ProcGen batch, ~0.3 GB of im2col matrices and activations) would otherwise be copied with
//! them on every learner step.

use ndarray::{ArrayView1, ArrayView2, ArrayView4, ArrayViewMut1, ArrayViewMut2, ArrayViewMut4};

/// A growable f32 tensor with a current shape.
#[derive(Debug, Default)]
pub struct Buffer {
    data: Vec<f32>,
    shape: Vec<usize>,
}

impl Clone for Buffer {
    /// An empty buffer: the contents of scratch space are never carried over.
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl Buffer {
    /// An empty buffer.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sets the shape; the contents are unspecified until written. Allocates only when the
    /// buffer has never held this many elements.
    pub fn reshape(&mut self, shape: &[usize]) {
        let len = shape.iter().product();
        self.data.resize(len, 0.0);
        self.shape.clear();
        self.shape.extend_from_slice(shape);
    }

    /// The current shape.
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// The elements, row-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// The elements, row-major, mutable.
    pub fn as_mut_slice(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// The contents as a 1-D view.
    pub fn view1(&self) -> ArrayView1<'_, f32> {
        ArrayView1::from(&self.data[..])
    }

    /// The contents as a mutable 1-D view.
    pub fn view1_mut(&mut self) -> ArrayViewMut1<'_, f32> {
        ArrayViewMut1::from(&mut self.data[..])
    }

    /// The contents as `[shape[0], rest]`.
    pub fn view2(&self) -> ArrayView2<'_, f32> {
        let (r, c) = self.dims2();
        ArrayView2::from_shape((r, c), &self.data).expect("length matches the stored shape")
    }

    /// The contents as a mutable `[shape[0], rest]`.
    pub fn view2_mut(&mut self) -> ArrayViewMut2<'_, f32> {
        let (r, c) = self.dims2();
        ArrayViewMut2::from_shape((r, c), &mut self.data).expect("length matches the stored shape")
    }

    /// The contents as a 4-D view of the stored 4-D shape.
    pub fn view4(&self) -> ArrayView4<'_, f32> {
        ArrayView4::from_shape(self.dims4(), &self.data).expect("length matches the stored shape")
    }

    /// The contents as a mutable 4-D view of the stored 4-D shape.
    pub fn view4_mut(&mut self) -> ArrayViewMut4<'_, f32> {
        let d = self.dims4();
        ArrayViewMut4::from_shape(d, &mut self.data).expect("length matches the stored shape")
    }

    fn dims2(&self) -> (usize, usize) {
        match self.shape.split_first() {
            Some((&r, rest)) => (r, rest.iter().product()),
            None => (1, self.data.len()),
        }
    }

    fn dims4(&self) -> (usize, usize, usize, usize) {
        match self.shape[..] {
            [a, b, c, d] => (a, b, c, d),
            _ => panic!("buffer of shape {:?} viewed as 4-D", self.shape),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clone_is_empty_scratch() {
        let mut b = Buffer::new();
        b.reshape(&[2, 3]);
        b.as_mut_slice().fill(1.0);
        let c = b.clone();
        assert!(c.as_slice().is_empty() && c.shape().is_empty());
        assert_eq!(b.as_slice(), &[1.0; 6]);
    }
}
