//! The dataset writer of a recording: the conversion of the engines' raw rows into the file's
//! columns (copies, sign flips and the derived views, piece by piece in parallel) and the
//! file's life (a temporary name until published). The formats' own parts are in
//! [`super::parquet`] and [`super::npz`].

use super::npz::Npz;
use super::{
    NPZ, PARQUET, RAW_ACT, RAW_CMD, RAW_FORCE, RAW_KT, RAW_SETPOINT, RAW_STATUS, RAW_WIND,
    RawBlock, columns, draw_columns, draw_values, fill_row, raw_width,
};
use crate::error::{Error, Result};
use crate::mc::Plan;
use crate::model::ModelKind;
use crate::scenario::{FieldGroup, RecordFormat};
use parquet::file::properties::WriterProperties;
use parquet::file::writer::SerializedFileWriter;
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn tmp_name(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".partial");
    path.with_file_name(name)
}

/// A dataset writer: receives blocks in sample order, converts them and writes them.
pub struct DatasetWriter {
    pub(super) path: PathBuf,
    pub(super) model: ModelKind,
    // Where each output column comes from, and the groups computed row by row ([`sources`]).
    pub(super) src: Vec<Src>,
    pub(super) derived: Vec<FieldGroup>,
    pub(super) ncols: usize,
    pub(super) drones: Vec<u64>,
    pub(super) dt: f64,
    pub(super) every: u32,
    pub(super) samples: u32,
    // Fields drop in order: the file is closed before `tmp` removes it (Windows cannot remove
    // an open file) when the writer is dropped unfinished.
    pub(super) kind: Kind,
    pub(super) tmp: TmpFile,
    pub(super) rows: u64,
}

/// The file being written, by format.
pub(super) enum Kind {
    Parquet {
        writer: Box<SerializedFileWriter<BufWriter<File>>>,
        props: Arc<WriterProperties>,
        // The drone column of one sample (UInt32 as INT32 bits), written once per sample.
        drone: Vec<i32>,
        // The per-drone columns ([`draw_columns`]), one value per recorded drone, written on
        // the rows of step 0 (the first block's first sample).
        draws: Vec<Vec<Option<f64>>>,
        // The encoded column chunks' buffers, one per column, kept from one row group to the
        // next: fresh buffers of this size would be faulted in page by page every block. Empty
        // until the first block.
        chunks: Vec<Vec<u8>>,
    },
    Npz(Box<Npz>),
}

/// Most values of a row: 59 for model Q with every field group and the status (field groups
/// are deduplicated by the plan); also bounds a raw row (42 values for model Q).
pub(super) const MAX_ROW: usize = 64;

/// Rows of an NPY piece transposed at a time: 16 rows of at most [`MAX_ROW`] values (4 KiB)
/// stay in L1.
const TILE_ROWS: usize = 16;

/// Rows per conversion piece: a piece of NPY rows (at most [`MAX_ROW`] f32 each) stays in L2.
pub(super) const PIECE_ROWS: usize = 4096;

/// Where an output column comes from: raw value `f` of the row, its negation (exact in f32),
/// or column `i` of the values computed row by row ([`fill_row`] over the derived groups).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Src {
    Raw(usize),
    Neg(usize),
    Derived(usize),
}

/// Converted rows of one piece of a block.
pub(super) struct Piece {
    pub(super) len: usize,
    pub(super) values: Vec<f32>,
}

/// Where each output column comes from, and the groups computed row by row (in column
/// order). Position, velocity and body rates are copies or sign flips of state components
/// where the model's description says so ([`crate::model::description::NedCopies`]: the state's
/// own values for models A and Q, sign flips for model B's Z-up position and velocity): the
/// controller's NED view takes them as they are, so copying them gives the same bits as
/// computing the view, for a fraction of the work.
fn sources(model: ModelKind, fields: &[FieldGroup]) -> (Vec<Src>, Vec<FieldGroup>) {
    let nd = model.state_dim();
    let ned = model.description().ned;
    let copy = |axes: [crate::model::description::Axis; 3]| -> Vec<Src> {
        axes.iter()
            .map(|a| {
                if a.negate {
                    Src::Neg(a.index)
                } else {
                    Src::Raw(a.index)
                }
            })
            .collect()
    };
    let mut src = Vec::new();
    let mut derived = Vec::new();
    let mut nder = 0;
    let raw = |from: usize, count: usize| (from..from + count).map(Src::Raw).collect();
    for &g in fields {
        let cols: Vec<Src> = match g {
            FieldGroup::State => raw(0, nd),
            FieldGroup::MotorCommands => raw(nd + RAW_CMD, 4),
            FieldGroup::MotorSpeeds => raw(nd + RAW_ACT, 4),
            FieldGroup::Setpoint => raw(nd + RAW_SETPOINT, 3),
            FieldGroup::Wind => raw(nd + RAW_WIND, 3),
            FieldGroup::Impulse => raw(nd + RAW_FORCE, 6),
            FieldGroup::RotorFactors => raw(nd + RAW_KT, 8),
            FieldGroup::Position => copy(ned.position),
            FieldGroup::Velocity => copy(ned.velocity),
            FieldGroup::BodyRates if ned.body_rates.is_some() => {
                copy(ned.body_rates.expect("checked"))
            }
            // Numbered below, in column order.
            FieldGroup::BodyRates | FieldGroup::Euler => vec![Src::Derived(0); 3],
            FieldGroup::Quaternion => vec![Src::Derived(0); 4],
            FieldGroup::Tilt => vec![Src::Derived(0)],
        };
        if matches!(cols[0], Src::Derived(_)) {
            derived.push(g);
            for _ in &cols {
                src.push(Src::Derived(nder));
                nder += 1;
            }
        } else {
            src.extend(cols);
        }
    }
    (src, derived)
}

impl DatasetWriter {
    /// Creates the writer of `plan`'s recording of `drones` (global indices) in `dir`; the
    /// drones' draws ([`draw_columns`]) are drawn again here from the plan, for the file's
    /// per-drone table.
    ///
    /// # Panics
    /// If a row has 64 columns or more, which a plan from [`RecordPlan::new`] (field groups
    /// deduplicated, 59 at most) never has.
    ///
    /// [`RecordPlan::new`]: super::RecordPlan::new
    pub fn create(
        dir: &Path,
        plan: &Plan,
        drones: Vec<u64>,
        meta: &serde_json::Value,
    ) -> Result<Self> {
        let r = plan.record.as_ref().expect("recording plan");
        let cols = columns(plan);
        // The conversion's row buffers hold a row and its status.
        assert!(cols.len() < MAX_ROW, "{} columns: a row fits", cols.len());
        let name = match r.format {
            RecordFormat::Parquet => PARQUET,
            RecordFormat::Npy => NPZ,
        };
        let path = dir.join(name);
        // Checked before the file exists: a bad level leaves nothing behind.
        let compression = super::parquet::compression(r)?;
        // Declared before the file so that it goes after it: an error below (a full disk while
        // the NPZ index arrays are written) leaves no temporary file either.
        let guard = TmpFile(Some(tmp_name(&path)));
        let tmp = guard.path();
        // Gathers the small writes (headers, Parquet page headers); pages and NPY pieces are
        // larger and pass straight through to the file.
        let file =
            BufWriter::with_capacity(64 << 10, File::create(tmp).map_err(|e| Error::io(tmp, e))?);
        let meta_text = serde_json::to_string(meta).expect("json");
        // The per-drone table, one row per recorded drone, in index order.
        let draw_cols = draw_columns(plan);
        let draw_rows: Vec<Vec<Option<f64>>> = drones
            .par_iter()
            .map(|&i| plan.setup(i).map(|d| draw_values(plan, &d)))
            .collect::<Result<_>>()?;
        let kind = match r.format {
            RecordFormat::Parquet => super::parquet::create(
                file,
                tmp,
                compression,
                &cols,
                &draw_cols,
                &draw_rows,
                &drones,
                meta_text,
            )?,
            RecordFormat::Npy => super::npz::create(
                file, tmp, plan, &cols, &draw_cols, &draw_rows, &drones, &meta_text,
            )?,
        };
        let (src, derived) = sources(plan.model, &r.fields);
        Ok(DatasetWriter {
            path,
            model: plan.model,
            src,
            derived,
            ncols: cols.len(),
            drones,
            dt: plan.dt,
            every: r.every,
            samples: r.samples,
            kind,
            tmp: guard,
            rows: 0,
        })
    }

    /// Computes the derived columns of block `b` in parallel, as pieces of [`PIECE_ROWS`]
    /// rows in (sample, drone) order, column by column.
    pub(super) fn convert(&self, b: &RawBlock) -> Vec<Piece> {
        let total = b.samples as usize * self.drones.len();
        (0..total.div_ceil(PIECE_ROWS))
            .into_par_iter()
            .map(|p| self.piece(b, p, false, Vec::new()))
            .collect()
    }

    /// Piece `p` of block `b`: rows `p * PIECE_ROWS..` in (sample, drone) order, either the
    /// derived columns only, column by column (Parquet: the others go straight from the
    /// block), or `row_major`, every column row by row with the status last (NPY); its values
    /// in `reuse`'s allocation.
    pub(super) fn piece(&self, b: &RawBlock, p: usize, row_major: bool, reuse: Vec<f32>) -> Piece {
        let (src, derived) = (&self.src, &self.derived);
        let nd = self.model.state_dim();
        let raw = raw_width(self.model);
        let n = self.drones.len();
        let nc = self.ncols;
        let total = b.samples as usize * n;
        let r0 = p * PIECE_ROWS;
        let len = PIECE_ROWS.min(total - r0);
        // Output column of each derived value.
        let der_at: Vec<usize> = (0..src.len())
            .filter(|&c| matches!(src[c], Src::Derived(_)))
            .collect();
        // Every value of the piece is written below: a reused buffer needs no zeroing.
        let mut values = reuse;
        let width = if row_major { nc + 1 } else { der_at.len() };
        values.truncate(len * width);
        values.resize(len * width, 0.0);
        let (k0, j0) = (r0 / n, r0 % n);
        // Rows (k, j) of the piece, in runs of one sample.
        let runs = {
            let mut v = Vec::new();
            let (mut k, mut j, mut t) = (k0, j0, 0);
            while t < len {
                let m = (n - j).min(len - t);
                v.push((k, j, t, m));
                t += m;
                (k, j) = (k + 1, 0);
            }
            v
        };
        if row_major {
            // The copies are a transpose: each value's run is read contiguously and spread
            // over a tile of rows in L1 (stores spread over the whole piece would each go to
            // L2), copied out whole; the derived values' slots get theirs below. The status
            // is the last value.
            let status = Src::Raw(nd + RAW_STATUS);
            let copies: Vec<(usize, usize, f32)> = src
                .iter()
                .chain([&status])
                .enumerate()
                .filter_map(|(c, s)| match *s {
                    Src::Raw(f) => Some((c, f, 1.0)),
                    Src::Neg(f) => Some((c, f, -1.0)),
                    Src::Derived(_) => None,
                })
                .collect();
            let mut tile = [0f32; TILE_ROWS * MAX_ROW];
            for &(k, j, t, m) in &runs {
                for q0 in (0..m).step_by(TILE_ROWS) {
                    let tm = TILE_ROWS.min(m - q0);
                    let tile = &mut tile[..tm * width];
                    for &(c, f, sign) in &copies {
                        let from = &b.data[(k * raw + f) * n + j + q0..][..tm];
                        for (row, &v) in tile.chunks_exact_mut(width).zip(from) {
                            row[c] = sign * v;
                        }
                    }
                    values[(t + q0) * width..][..tm * width].copy_from_slice(tile);
                }
            }
        }
        if !der_at.is_empty() {
            let mut rawrow = [0f32; MAX_ROW];
            let mut row = [0f32; MAX_ROW];
            let nder = der_at.len();
            for &(k, j, t, m) in &runs {
                for q in 0..m {
                    for (f, v) in rawrow[..raw].iter_mut().enumerate() {
                        *v = b.data[(k * raw + f) * n + j + q];
                    }
                    fill_row(self.model, derived, &rawrow[..raw], &mut row[..nder]);
                    let tt = t + q;
                    for (i, &c) in der_at.iter().enumerate() {
                        if row_major {
                            values[tt * width + c] = row[i];
                        } else {
                            values[i * len + tt] = row[i];
                        }
                    }
                }
            }
        }
        Piece { len, values }
    }

    /// Converts and writes one block: one Parquet row group, its columns encoded in parallel,
    /// or the next rows of the NPY array. Returns the block's buffer, for the engine to fill
    /// with a later block.
    pub fn write(&mut self, b: RawBlock) -> Result<Vec<f32>> {
        let raw = raw_width(self.model);
        let n = self.drones.len();
        let s = b.samples as usize;
        if b.data.len() != n * s * raw {
            return Err(Error::LengthMismatch {
                field: "recorded block".into(),
                expected: n * s * raw,
                got: b.data.len(),
            });
        }
        if matches!(self.kind, Kind::Npz(_)) {
            return self.write_npz(b);
        }
        self.write_parquet(b)
    }

    /// Completes the file under its temporary name; [`Finished::publish`] gives it its final
    /// name once the rest of the run has succeeded. A writer that did not get every row returns
    /// an error. The file is not synced: the rename protects against a killed run, and an fsync
    /// would tie every run to the disk's speed (313 MB/s here against 4 GB/s into the page
    /// cache). On an error the temporary file is removed (as it is when the writer is dropped
    /// unfinished); only a killed run leaves one behind.
    pub fn finish(self) -> Result<Finished> {
        let expected = self.drones.len() as u64 * self.samples as u64;
        if self.rows != expected {
            return Err(Error::LengthMismatch {
                field: format!("{} rows", self.path.display()),
                expected: expected as usize,
                got: self.rows as usize,
            });
        }
        let tmp = self.tmp.path();
        match self.kind {
            Kind::Parquet { writer, .. } => {
                let mut inner = writer
                    .into_inner()
                    .map_err(|e| super::parquet::parquet_io(tmp, e))?;
                inner.flush().map_err(|e| Error::io(tmp, e))?;
            }
            Kind::Npz(mut z) => z.finish(tmp)?,
        }
        Ok(Finished {
            tmp: self.tmp,
            path: self.path,
            rows: self.rows,
        })
    }
}

/// A temporary file, removed when dropped unless [`Self::keep`] has taken it: an unfinished
/// or unpublished dataset (an error in the engine, the writer or the rest of the run) leaves no
/// temporary file; only a killed run does.
#[derive(Debug)]
pub(super) struct TmpFile(Option<PathBuf>);

impl TmpFile {
    pub(super) fn path(&self) -> &Path {
        self.0.as_deref().expect("a temporary file until kept")
    }

    fn keep(mut self) {
        self.0 = None;
    }
}

impl Drop for TmpFile {
    fn drop(&mut self) {
        if let Some(p) = &self.0 {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// A complete dataset still under its temporary name.
#[derive(Debug)]
pub struct Finished {
    tmp: TmpFile,
    path: PathBuf,
    rows: u64,
}

impl Finished {
    /// Rows written (drones x samples).
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Renames the file to its final name; returns that path and the row count.
    pub fn publish(self) -> Result<(PathBuf, u64)> {
        std::fs::rename(self.tmp.path(), &self.path).map_err(|e| Error::io(&self.path, e))?;
        self.tmp.keep();
        Ok((self.path, self.rows))
    }
}
