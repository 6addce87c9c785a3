use crate::{CoreError, ScanGeometry};

/// Segmentation classes, with the authors' label values
/// (`../shared/reference/authors-setup.md`: 0 background, 1 needle, 2 ILM,
/// 3 RPE). Only the *top surface* of each class along an A-scan is used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Label {
    Background = 0,
    Needle = 1,
    Ilm = 2,
    Rpe = 3,
}

impl Label {
    /// All foreground classes, in label order.
    pub const FOREGROUND: [Label; 3] = [Label::Needle, Label::Ilm, Label::Rpe];
    /// The label for a raw value, if it is one of the four classes.
    pub fn from_u8(v: u8) -> Option<Label> {
        match v {
            0 => Some(Label::Background),
            1 => Some(Label::Needle),
            2 => Some(Label::Ilm),
            3 => Some(Label::Rpe),
            _ => None,
        }
    }
}

/// One grey-scale B-scan, stored A-scan-major: `data[col * rows + row]`.
#[derive(Debug, Clone, PartialEq)]
pub struct BScan {
    a_scans: usize,
    rows: usize,
    data: Vec<u8>,
}

impl BScan {
    /// A black B-scan of the given size.
    pub fn zeros(a_scans: usize, rows: usize) -> Self {
        Self {
            a_scans,
            rows,
            data: vec![0; a_scans * rows],
        }
    }
    /// Wraps an A-scan-major buffer, checking its size.
    pub fn from_a_scan_major(
        a_scans: usize,
        rows: usize,
        data: Vec<u8>,
    ) -> Result<Self, CoreError> {
        if data.len() != a_scans * rows {
            return Err(CoreError::SizeMismatch {
                expected_cols: a_scans,
                expected_rows: rows,
                got: format!("{} bytes", data.len()),
            });
        }
        Ok(Self {
            a_scans,
            rows,
            data,
        })
    }
    /// Builds a B-scan from a row-major image (`img[row * width + col]`), as
    /// image files store it.
    pub fn from_row_major(width: usize, height: usize, img: &[u8]) -> Result<Self, CoreError> {
        if width.checked_mul(height) != Some(img.len()) {
            return Err(CoreError::SizeMismatch {
                expected_cols: width,
                expected_rows: height,
                got: format!("{} bytes", img.len()),
            });
        }
        let mut data = vec![0u8; img.len()];
        // A zero-width image has no pixels (and `chunks_exact(0)` panics).
        for (r, line) in img.chunks_exact(width.max(1)).enumerate() {
            for (c, &v) in line.iter().enumerate() {
                data[c * height + r] = v;
            }
        }
        Ok(Self {
            a_scans: width,
            rows: height,
            data,
        })
    }
    /// Writes the pixels row-major into `out` (resized as needed).
    pub fn to_row_major(&self, out: &mut Vec<u8>) {
        out.clear();
        out.resize(self.data.len(), 0);
        for c in 0..self.a_scans {
            let col = self.a_scan(c);
            for (r, &v) in col.iter().enumerate() {
                out[r * self.a_scans + c] = v;
            }
        }
    }
    /// Number of A-scans (columns).
    pub fn a_scans(&self) -> usize {
        self.a_scans
    }
    /// Number of rows (depth samples).
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// One A-scan, top (row 0) first.
    #[inline]
    pub fn a_scan(&self, col: usize) -> &[u8] {
        &self.data[col * self.rows..(col + 1) * self.rows]
    }
    /// One A-scan, mutable.
    #[inline]
    pub fn a_scan_mut(&mut self, col: usize) -> &mut [u8] {
        let r = self.rows;
        &mut self.data[col * r..(col + 1) * r]
    }
    /// Pixel at (col, row).
    #[inline]
    pub fn get(&self, col: usize, row: usize) -> u8 {
        self.data[col * self.rows + row]
    }
    /// The raw A-scan-major buffer.
    pub fn data(&self) -> &[u8] {
        &self.data
    }
    /// The raw A-scan-major buffer, mutable.
    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }
    /// Checks the size against a geometry.
    pub fn check_size(&self, g: &ScanGeometry) -> Result<(), CoreError> {
        if self.a_scans != g.a_scans || self.rows != g.rows {
            return Err(CoreError::SizeMismatch {
                expected_cols: g.a_scans,
                expected_rows: g.rows,
                got: format!("{} A-scans x {} rows", self.a_scans, self.rows),
            });
        }
        Ok(())
    }
}

/// A per-pixel label map with the same layout as [`BScan`].
#[derive(Debug, Clone, PartialEq)]
pub struct LabelMap {
    a_scans: usize,
    rows: usize,
    data: Vec<u8>,
}

impl LabelMap {
    /// An all-background map.
    pub fn zeros(a_scans: usize, rows: usize) -> Self {
        Self {
            a_scans,
            rows,
            data: vec![0; a_scans * rows],
        }
    }
    /// Number of A-scans.
    pub fn a_scans(&self) -> usize {
        self.a_scans
    }
    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }
    /// Labels of one A-scan.
    #[inline]
    pub fn a_scan(&self, col: usize) -> &[u8] {
        &self.data[col * self.rows..(col + 1) * self.rows]
    }
    /// Labels of one A-scan, mutable.
    #[inline]
    pub fn a_scan_mut(&mut self, col: usize) -> &mut [u8] {
        let r = self.rows;
        &mut self.data[col * r..(col + 1) * r]
    }
    /// Label at (col, row).
    #[inline]
    pub fn get(&self, col: usize, row: usize) -> u8 {
        self.data[col * self.rows + row]
    }
    /// Resets every pixel to background.
    pub fn clear(&mut self) {
        self.data.fill(0);
    }
    /// Raw buffer.
    pub fn data(&self) -> &[u8] {
        &self.data
    }
    /// Top surface of `label` along A-scan `col`: the first row holding it.
    #[inline]
    pub fn top_row(&self, col: usize, label: Label) -> Option<usize> {
        let v = label as u8;
        self.a_scan(col).iter().position(|&x| x == v)
    }
}

/// Five (by default) B-scans acquired in a row, with their timestamps.
///
/// `t_bscan_s[b]` is the mid-acquisition time of B-scan `b`;
/// `t_start_s`/`t_end_s` bound the whole B5-scan. Synthetic scans also carry
/// their ground-truth label maps (`truth`); real scans leave it `None`.
#[derive(Debug, Clone)]
pub struct B5Scan {
    /// Sequence number assigned by the source.
    pub seq: u64,
    /// Start of acquisition of the first B-scan.
    pub t_start_s: f64,
    /// End of acquisition of the last B-scan.
    pub t_end_s: f64,
    /// Mid-acquisition time of each B-scan.
    pub t_bscan_s: Vec<f64>,
    /// The B-scans, in slow-axis order.
    pub bscans: Vec<BScan>,
    /// Ground truth, synthetic scans only.
    pub truth: Option<Vec<LabelMap>>,
}

impl B5Scan {
    /// An empty B5-scan with allocated buffers for a geometry.
    pub fn allocate(g: &ScanGeometry, with_truth: bool) -> Self {
        Self {
            seq: 0,
            t_start_s: 0.0,
            t_end_s: 0.0,
            t_bscan_s: vec![0.0; g.n_bscans],
            bscans: (0..g.n_bscans)
                .map(|_| BScan::zeros(g.a_scans, g.rows))
                .collect(),
            truth: with_truth.then(|| {
                (0..g.n_bscans)
                    .map(|_| LabelMap::zeros(g.a_scans, g.rows))
                    .collect()
            }),
        }
    }
    /// Mid-acquisition time of the whole B5-scan.
    pub fn t_mid_s(&self) -> f64 {
        0.5 * (self.t_start_s + self.t_end_s)
    }
    /// Checks B-scan count and sizes against a geometry.
    pub fn check(&self, g: &ScanGeometry) -> Result<(), CoreError> {
        if self.bscans.len() != g.n_bscans {
            return Err(CoreError::WrongBScanCount {
                expected: g.n_bscans,
                got: self.bscans.len(),
            });
        }
        self.bscans.iter().try_for_each(|b| b.check_size(g))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn row_major_round_trip() {
        let img: Vec<u8> = (0..12).collect();
        let b = BScan::from_row_major(4, 3, &img).unwrap();
        assert_eq!(b.get(1, 2), 9);
        assert_eq!(b.a_scan(1), &[1, 5, 9]);
        let mut back = Vec::new();
        b.to_row_major(&mut back);
        assert_eq!(back, img);
    }
    #[test]
    fn wrong_size_is_an_error() {
        assert!(BScan::from_row_major(4, 3, &[0; 11]).is_err());
        // Found by fuzzing: a zero-width image panicked; sizes overflowed.
        let empty = BScan::from_row_major(0, 5, &[]).unwrap();
        assert_eq!((empty.a_scans(), empty.rows()), (0, 5));
        assert!(BScan::from_row_major(usize::MAX, 2, &[0; 2]).is_err());
        let b = BScan::zeros(10, 64);
        assert!(b.check_size(&ScanGeometry::default()).is_err());
    }
    #[test]
    fn top_row_finds_first_occurrence() {
        let mut m = LabelMap::zeros(2, 8);
        m.a_scan_mut(1)[3..6].fill(Label::Ilm as u8);
        m.a_scan_mut(1)[6] = Label::Rpe as u8;
        assert_eq!(m.top_row(1, Label::Ilm), Some(3));
        assert_eq!(m.top_row(1, Label::Rpe), Some(6));
        assert_eq!(m.top_row(0, Label::Ilm), None);
        assert_eq!(Label::from_u8(3), Some(Label::Rpe));
        assert_eq!(Label::from_u8(9), None);
    }
}
