//! Little-endian byte layouts of the methods' checkpoint files: counts as u64, floats as
//! f32, read back with every length checked.

use ndarray::{ArrayD, IxDyn};

/// A method's JSON state file `name` from its checkpoint files.
pub(crate) fn json_file(
    files: &std::collections::BTreeMap<String, Vec<u8>>,
    name: &str,
) -> Result<serde_json::Value, String> {
    let bytes = files
        .get(name)
        .ok_or_else(|| format!("{name} is missing"))?;
    serde_json::from_slice(bytes).map_err(|e| format!("{name} is corrupt: {e}"))
}

/// Tensors as `[n][ndim, dims…, f32 values…]`, little-endian.
pub(crate) fn tensors_to_bytes(tensors: &[ArrayD<f32>]) -> Vec<u8> {
    let mut out = Vec::new();
    put(&mut out, tensors.len() as u64);
    for t in tensors {
        put(&mut out, t.ndim() as u64);
        for &d in t.shape() {
            put(&mut out, d as u64);
        }
        out.extend(t.iter().flat_map(|x| x.to_le_bytes()));
    }
    out
}

pub(crate) fn tensors_from_bytes(bytes: &[u8]) -> Result<Vec<ArrayD<f32>>, String> {
    let mut r = Reader::new(bytes);
    let n = r.u64()? as usize;
    (0..n)
        .map(|_| {
            let ndim = r.u64()? as usize;
            let shape: Vec<usize> = (0..ndim)
                .map(|_| r.u64().map(|d| d as usize))
                .collect::<Result<_, _>>()?;
            let len = shape.iter().product();
            let values = r.f32s(len)?;
            ArrayD::from_shape_vec(IxDyn(&shape), values).map_err(|e| e.to_string())
        })
        .collect()
}

pub(crate) fn put(out: &mut Vec<u8>, v: u64) {
    out.extend(v.to_le_bytes());
}

pub(crate) struct Reader<R> {
    src: R,
    /// Bytes not yet read: a length is checked against it before anything is allocated.
    left: u64,
    at: u64,
    buf: Vec<u8>,
}

impl<'a> Reader<&'a [u8]> {
    pub(crate) fn new(bytes: &'a [u8]) -> Self {
        Self::sized(bytes, bytes.len() as u64)
    }
}

impl<R: std::io::Read> Reader<R> {
    /// Reads the `len` bytes of `src` (a file, in pieces, whatever its size).
    pub(crate) fn sized(src: R, len: u64) -> Self {
        Self {
            src,
            left: len,
            at: 0,
            buf: Vec::new(),
        }
    }

    /// Bytes not yet read.
    pub(crate) fn left(&self) -> u64 {
        self.left
    }

    /// Every byte was read.
    pub(crate) fn finish(&self) -> Result<(), String> {
        match self.left {
            0 => Ok(()),
            n => Err(format!("{n} trailing bytes")),
        }
    }

    pub(crate) fn take(&mut self, n: usize) -> Result<&[u8], String> {
        if n as u64 > self.left {
            return Err(format!("truncated at byte {} (wanted {n} more)", self.at));
        }
        self.buf.resize(n, 0);
        self.src
            .read_exact(&mut self.buf)
            .map_err(|e| format!("at byte {}: {e}", self.at))?;
        self.at += n as u64;
        self.left -= n as u64;
        Ok(&self.buf)
    }
    pub(crate) fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    pub(crate) fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    pub(crate) fn f32s(&mut self, n: usize) -> Result<Vec<f32>, String> {
        let bytes = self.take(n.checked_mul(4).ok_or("size overflow")?)?;
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }
}
