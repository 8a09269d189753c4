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

pub(crate) struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, at: 0 }
    }

    /// Every byte was read.
    pub(crate) fn finish(&self) -> Result<(), String> {
        match self.bytes.len() - self.at {
            0 => Ok(()),
            n => Err(format!("{n} trailing bytes")),
        }
    }

    pub(crate) fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or_else(|| format!("truncated at byte {} (wanted {n} more)", self.at))?;
        let out = &self.bytes[self.at..end];
        self.at = end;
        Ok(out)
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
