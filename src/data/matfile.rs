//! The one thing we read from MATLAB files: the first numeric 2-D matrix of a level-5 `.mat`
//! (such as the Washington dataset's `splits.mat`, 51 categories × 10 trials of held-out
//! instance numbers). Written here because no maintained crate reads level-5 files without a
//! large dependency tree; compressed elements are inflated with flate2.

use std::io::Read;

use anyhow::{Context, Result, bail};

const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;

/// A column-major matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct Matrix {
    pub rows: usize,
    pub cols: usize,
    pub values: Vec<f64>,
}

impl Matrix {
    pub fn at(&self, row: usize, col: usize) -> f64 {
        self.values[row + col * self.rows]
    }
}

struct Cursor<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes(b.try_into().expect("four bytes")))
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len());
        let Some(end) = end else {
            bail!("truncated at byte {} (wanted {n} more)", self.pos);
        };
        let out = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    /// One data element: (type, payload), honouring the small-element form and 8-byte padding.
    fn element(&mut self) -> Result<(u32, &'a [u8])> {
        let first = self.u32()?;
        if first >> 16 != 0 {
            let (kind, len) = (first & 0xffff, (first >> 16) as usize);
            let data = self.take(4)?;
            return Ok((kind, &data[..len.min(4)]));
        }
        let len = self.u32()? as usize;
        let data = self.take(len)?;
        if first != MI_COMPRESSED {
            self.take((8 - len % 8) % 8).ok();
        }
        Ok((first, data))
    }

    fn done(&self) -> bool {
        self.pos >= self.bytes.len()
    }
}

/// The most a compressed element may inflate to.
const MAX_INFLATED: u64 = 64 << 20;

fn numbers(kind: u32, data: &[u8]) -> Result<Vec<f64>> {
    macro_rules! decode {
        ($t:ty) => {
            data.chunks_exact(std::mem::size_of::<$t>())
                .map(|c| <$t>::from_le_bytes(c.try_into().expect("sized chunk")) as f64)
                .collect()
        };
    }
    Ok(match kind {
        1 => data.iter().map(|&b| b as i8 as f64).collect(),
        2 => data.iter().map(|&b| b as f64).collect(),
        3 => decode!(i16),
        4 => decode!(u16),
        5 => decode!(i32),
        6 => decode!(u32),
        7 => decode!(f32),
        9 => decode!(f64),
        12 => decode!(i64),
        13 => decode!(u64),
        other => bail!("unsupported numeric type {other}"),
    })
}

/// A matrix element's payload → the matrix, or None for non-numeric arrays.
fn matrix(payload: &[u8]) -> Result<Option<Matrix>> {
    let mut c = Cursor {
        bytes: payload,
        pos: 0,
    };
    let (_, flags) = c.element()?;
    let class = flags.first().copied().unwrap_or(0);
    // Classes 6..=15 are the numeric ones (double … uint64).
    if !(6..=15).contains(&class) {
        return Ok(None);
    }
    let (kind, dims) = c.element()?;
    let dims: Vec<usize> = numbers(kind, dims)?
        .into_iter()
        .map(|d| d as usize)
        .collect();
    if dims.len() != 2 {
        return Ok(None);
    }
    let _name = c.element()?;
    let (kind, real) = c.element()?;
    let values = numbers(kind, real)?;
    let Some(count) = dims[0].checked_mul(dims[1]) else {
        bail!("matrix of {}×{} is too large", dims[0], dims[1]);
    };
    if values.len() != count {
        bail!(
            "matrix of {}×{} holds {} values",
            dims[0],
            dims[1],
            values.len()
        );
    }
    Ok(Some(Matrix {
        rows: dims[0],
        cols: dims[1],
        values,
    }))
}

/// The first numeric 2-D matrix of a level-5 `.mat` file's bytes.
pub fn parse(bytes: &[u8]) -> Result<Matrix> {
    if bytes.len() < 128 {
        bail!("too short for a MATLAB level-5 file");
    }
    match &bytes[126..128] {
        b"IM" => {}
        b"MI" => bail!("big-endian MATLAB files are not supported"),
        _ => bail!("not a MATLAB level-5 file (use -v7 or earlier, not -v7.3)"),
    }
    let mut c = Cursor {
        bytes: &bytes[128..],
        pos: 0,
    };
    while !c.done() {
        let (kind, data) = c.element()?;
        let found = match kind {
            MI_MATRIX => matrix(data)?,
            MI_COMPRESSED => {
                let mut inflated = Vec::new();
                // A splits matrix is kilobytes; the cap stops a decompression bomb.
                flate2::read::ZlibDecoder::new(data)
                    .take(MAX_INFLATED + 1)
                    .read_to_end(&mut inflated)
                    .context("corrupt compressed element")?;
                if inflated.len() as u64 > MAX_INFLATED {
                    bail!(
                        "a compressed element inflates past {} MiB",
                        MAX_INFLATED >> 20
                    );
                }
                let mut inner = Cursor {
                    bytes: &inflated,
                    pos: 0,
                };
                match inner.element()? {
                    (MI_MATRIX, payload) => matrix(payload)?,
                    _ => None,
                }
            }
            _ => None,
        };
        if let Some(m) = found {
            return Ok(m);
        }
    }
    bail!("no numeric 2-D matrix found")
}

/// Reads the first numeric 2-D matrix of a level-5 `.mat` file.
pub fn read_matrix(path: &std::path::Path) -> Result<Matrix> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    parse(&bytes).with_context(|| format!("{}", path.display()))
}

#[cfg(test)]
pub mod tests {
    use super::*;

    fn element(kind: u32, data: &[u8]) -> Vec<u8> {
        let mut out = kind.to_le_bytes().to_vec();
        out.extend((data.len() as u32).to_le_bytes());
        out.extend(data);
        out.resize(out.len().div_ceil(8) * 8, 0);
        out
    }

    /// A level-5 file holding one double matrix named `splits`, optionally compressed.
    pub fn mat_file(rows: usize, cols: usize, column_major: &[f64], compressed: bool) -> Vec<u8> {
        let mut header = vec![b' '; 116];
        header[..10].copy_from_slice(b"MATLAB 5.0");
        header.extend([0u8; 8]);
        header.extend(0x0100u16.to_le_bytes());
        header.extend(b"IM");
        let mut payload = element(6, &[6, 0, 0, 0, 0, 0, 0, 0]);
        let dims: Vec<u8> = [rows as i32, cols as i32]
            .iter()
            .flat_map(|d| d.to_le_bytes())
            .collect();
        payload.extend(element(5, &dims));
        payload.extend(element(1, b"splits"));
        let real: Vec<u8> = column_major.iter().flat_map(|v| v.to_le_bytes()).collect();
        payload.extend(element(9, &real));
        let matrix = element(MI_MATRIX, &payload);
        if compressed {
            use std::io::Write;
            let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
            z.write_all(&matrix).unwrap();
            let packed = z.finish().unwrap();
            let mut out = MI_COMPRESSED.to_le_bytes().to_vec();
            out.extend((packed.len() as u32).to_le_bytes());
            out.extend(packed);
            header.extend(out);
        } else {
            header.extend(matrix);
        }
        header
    }

    #[test]
    fn reads_plain_and_compressed_matrices() {
        let values: Vec<f64> = (0..6).map(|v| v as f64 + 1.0).collect();
        for compressed in [false, true] {
            let m = parse(&mat_file(2, 3, &values, compressed)).unwrap();
            assert_eq!((m.rows, m.cols), (2, 3));
            assert_eq!(m.at(1, 2), 6.0);
            assert_eq!(m.at(1, 0), 2.0);
        }
    }

    #[test]
    fn rejects_what_it_cannot_read() {
        assert!(parse(b"short").is_err());
        let mut v73 = mat_file(1, 1, &[1.0], false);
        v73[126..128].copy_from_slice(b"\0\0");
        assert!(format!("{:#}", parse(&v73).unwrap_err()).contains("level-5"));
        let truncated = &mat_file(2, 2, &[1.0; 4], false)[..150];
        assert!(parse(truncated).is_err());
        // Found by the `mat_file` fuzz target: dimensions whose product overflows.
        let overflow = include_bytes!("../../fuzz/seeds/mat_file/dims_overflow.mat");
        assert!(format!("{:#}", parse(overflow).unwrap_err()).contains("too large"));
    }
}
