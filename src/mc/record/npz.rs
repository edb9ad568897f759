//! The NPZ writer of a recording (`trajectories.npz`): an uncompressed zip of NPY arrays (the
//! index arrays, names, units, metadata and draws first, then `data.npy` row by row), abandoned
//! without a central directory when it fails or is dropped unfinished.

use super::writer::{DatasetWriter, Kind, PIECE_ROWS, Piece};
use super::{Column, DrawColumn, RawBlock};
use crate::error::{Error, Result};
use crate::mc::Plan;
use rayon::prelude::*;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};

/// The NPZ archive being written. Dropped unfinished (an error in the engine or the writer), or
/// failing to complete, it abandons its file before the zip writer's own drop completes the
/// archive: that would write a central directory into a file about to be removed, and on a
/// full disk print its failure to stderr.
pub(super) struct Npz {
    zip: Option<zip::ZipWriter<NpzFile>>,
    state: Arc<AtomicU8>,
}

/// [`NpzFile`] states: writing through, completing the archive (the first error abandons the
/// file), abandoned.
const LIVE: u8 = 0;
const FINISHING: u8 = 1;
const GONE: u8 = 2;

impl Npz {
    fn new(file: BufWriter<File>) -> Self {
        let state = Arc::new(AtomicU8::new(LIVE));
        let file = NpzFile {
            file,
            state: state.clone(),
            pos: 0,
            end: 0,
        };
        Npz {
            zip: Some(zip::ZipWriter::new(file)),
            state,
        }
    }

    fn zip(&mut self) -> &mut zip::ZipWriter<NpzFile> {
        self.zip.as_mut().expect("an archive until finished")
    }

    /// Completes the archive and flushes it to the file. On an error the zip writer, dropped
    /// inside `finish`, would try again: the file is abandoned by then.
    pub(super) fn finish(&mut self, tmp: &Path) -> Result<()> {
        self.state.store(FINISHING, Ordering::Relaxed);
        let zip = self.zip.take().expect("an archive until finished");
        let mut inner = zip.finish().map_err(|e| zip_err(tmp, e))?;
        inner.flush().map_err(|e| Error::io(tmp, e))
    }
}

impl Drop for Npz {
    fn drop(&mut self) {
        self.state.store(GONE, Ordering::Relaxed);
    }
}

/// The NPZ archive's file. Once abandoned it takes the zip writer's writes and seeks without
/// touching the file, following the position they would have left.
struct NpzFile {
    file: BufWriter<File>,
    state: Arc<AtomicU8>,
    // The zip writer's position, and the length it has written.
    pos: u64,
    end: u64,
}

impl NpzFile {
    fn gone(&self) -> bool {
        self.state.load(Ordering::Relaxed) == GONE
    }

    /// Passes `r` on; an error while the archive is being completed abandons the file.
    fn check<T>(&self, r: std::io::Result<T>) -> std::io::Result<T> {
        if let Err(e) = &r
            && e.kind() != std::io::ErrorKind::Interrupted
        {
            let _ =
                self.state
                    .compare_exchange(FINISHING, GONE, Ordering::Relaxed, Ordering::Relaxed);
        }
        r
    }
}

impl Write for NpzFile {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let n = match self.gone() {
            true => b.len(),
            false => {
                let r = self.file.write(b);
                self.check(r)?
            }
        };
        self.pos += n as u64;
        self.end = self.end.max(self.pos);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self.gone() {
            true => Ok(()),
            false => {
                let r = self.file.flush();
                self.check(r)
            }
        }
    }
}

impl Seek for NpzFile {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.pos = match self.gone() {
            false => {
                let r = self.file.seek(to);
                self.check(r)?
            }
            true => match to {
                SeekFrom::Start(p) => Some(p),
                SeekFrom::Current(d) => self.pos.checked_add_signed(d),
                SeekFrom::End(d) => self.end.checked_add_signed(d),
            }
            .ok_or(std::io::ErrorKind::InvalidInput)?,
        };
        Ok(self.pos)
    }

    // Exact in both states, and without the flush a seek of the BufWriter costs.
    fn stream_position(&mut self) -> std::io::Result<u64> {
        Ok(self.pos)
    }
}

fn zip_err(path: &Path, e: zip::result::ZipError) -> Error {
    match e {
        zip::result::ZipError::Io(io) => Error::io(path, io),
        other => Error::Json {
            path: path.to_path_buf(),
            reason: format!("npz: {other}"),
        },
    }
}

/// The NPY v2 header of an array (`descr` as numpy spells it), padded to 64 bytes.
fn npy_header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims = match shape {
        [] => String::new(),
        [n] => format!("{n},"),
        s => s
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", "),
    };
    let dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({dims}), }}");
    let mut h = b"\x93NUMPY\x02\x00".to_vec();
    let unpadded = h.len() + 4 + dict.len() + 1;
    let pad = unpadded.div_ceil(64) * 64 - unpadded;
    let len = (dict.len() + pad + 1) as u32;
    h.extend_from_slice(&len.to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h.extend(std::iter::repeat_n(b' ', pad));
    h.push(b'\n');
    h
}

/// A numpy unicode array (`<U{width}`) of `items`.
fn npy_strings(items: &[&str], scalar: bool) -> Vec<u8> {
    let width = items
        .iter()
        .map(|s| s.chars().count())
        .max()
        .unwrap_or(1)
        .max(1);
    let shape: Vec<usize> = if scalar { vec![] } else { vec![items.len()] };
    let mut out = npy_header(&format!("<U{width}"), &shape);
    for s in items {
        let mut n = 0;
        for c in s.chars() {
            out.extend_from_slice(&(c as u32).to_le_bytes());
            n += 1;
        }
        for _ in n..width {
            out.extend_from_slice(&0u32.to_le_bytes());
        }
    }
    out
}

/// The NPZ archive of a new writer, its index, name, unit, metadata and draw arrays written,
/// `data.npy` started.
#[allow(
    clippy::too_many_arguments,
    reason = "the header DatasetWriter::create builds once for either format"
)]
pub(super) fn create(
    file: BufWriter<File>,
    tmp: &Path,
    plan: &Plan,
    cols: &[Column],
    draw_cols: &[DrawColumn],
    draw_rows: &[Vec<Option<f64>>],
    drones: &[u64],
    meta_text: &str,
) -> Result<Kind> {
    let r = plan.record.as_ref().expect("recording plan");
    // Wrapped first: a failure below drops it abandoned.
    let mut npz = Box::new(Npz::new(file));
    let z = npz.zip();
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .large_file(true);
    let s = r.samples as usize;
    let mut entry = |name: &str, bytes: &[u8]| -> Result<()> {
        z.start_file(name, opts).map_err(|e| zip_err(tmp, e))?;
        z.write_all(bytes).map_err(|e| Error::io(tmp, e))
    };
    let mut b = npy_header("<u4", &[s]);
    (0..r.samples).for_each(|k| b.extend_from_slice(&r.step_of(k).to_le_bytes()));
    entry("step.npy", &b)?;
    let mut b = npy_header("<f8", &[s]);
    (0..r.samples)
        .for_each(|k| b.extend_from_slice(&(r.step_of(k) as f64 * plan.dt).to_le_bytes()));
    entry("time_s.npy", &b)?;
    let mut b = npy_header("<u8", &[drones.len()]);
    drones
        .iter()
        .for_each(|d| b.extend_from_slice(&d.to_le_bytes()));
    entry("drone.npy", &b)?;
    let mut names: Vec<&str> = cols.iter().map(|c| c.name.as_str()).collect();
    names.push("status");
    entry("fields.npy", &npy_strings(&names, false))?;
    let mut units: Vec<&str> = cols.iter().map(|c| c.unit).collect();
    units.push("1");
    entry("units.npy", &npy_strings(&units, false))?;
    entry("metadata.npy", &npy_strings(&[meta_text], true))?;
    // The per-drone table: NaN for a fault the drone does not get.
    let mut b = npy_header("<f8", &[drones.len(), draw_cols.len()]);
    for v in draw_rows.iter().flatten() {
        b.extend_from_slice(&v.unwrap_or(f64::NAN).to_le_bytes());
    }
    entry("draws.npy", &b)?;
    let names: Vec<&str> = draw_cols.iter().map(|c| c.name.as_str()).collect();
    entry("draw_fields.npy", &npy_strings(&names, false))?;
    let units: Vec<&str> = draw_cols.iter().map(|c| c.unit).collect();
    entry("draw_units.npy", &npy_strings(&units, false))?;
    z.start_file("data.npy", opts)
        .map_err(|e| zip_err(tmp, e))?;
    z.write_all(&npy_header("<f4", &[s, drones.len(), cols.len() + 1]))
        .map_err(|e| Error::io(tmp, e))?;
    Ok(Kind::Npz(npz))
}

impl DatasetWriter {
    /// Writes the rows of block `b` (its length checked by [`DatasetWriter::write`]) to the
    /// NPY array.
    pub(super) fn write_npz(&mut self, b: RawBlock) -> Result<Vec<f32>> {
        let total = b.samples as usize * self.drones.len();
        // Rows are written a few pieces at a time, each while it is still in cache, through
        // recycled buffers, straight past the BufWriter (pieces exceed its capacity):
        // converting the whole block first costs more memory traffic than the conversion.
        // Copies are a transpose, cheap enough for the writer thread alone; the derived
        // NED / FRD views (f64 trigonometry per row) take a piece per thread.
        let batch = match self.derived.is_empty() {
            true => 1,
            false => rayon::current_num_threads().max(1),
        };
        let count = total.div_ceil(PIECE_ROWS);
        let mut spare: Vec<Vec<f32>> = Vec::new();
        for first in (0..count).step_by(batch) {
            let ids: Vec<(usize, Vec<f32>)> = (first..count.min(first + batch))
                .map(|p| (p, spare.pop().unwrap_or_default()))
                .collect();
            let make = |(p, buf)| self.piece(&b, p, true, buf);
            // A lone piece stays on the writer thread, off the simulation's pool.
            let pieces: Vec<Piece> = if ids.len() == 1 {
                ids.into_iter().map(make).collect()
            } else {
                ids.into_par_iter().map(make).collect()
            };
            let Kind::Npz(z) = &mut self.kind else {
                unreachable!("write checked the format")
            };
            for piece in pieces {
                z.zip()
                    .write_all(bytemuck::cast_slice(&piece.values))
                    .map_err(|e| Error::io(self.tmp.path(), e))?;
                spare.push(piece.values);
            }
        }
        self.rows += total as u64;
        Ok(b.data)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts() -> zip::write::SimpleFileOptions {
        zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .large_file(true)
    }

    #[test]
    fn a_failed_completion_abandons_the_archive() {
        // On a full disk: starting or writing the data array fails, and so does completing the
        // archive; by then the file is abandoned, so the zip writer's drop (inside its
        // `finish`) does not try again on the file and print its failure.
        let path = Path::new("/dev/full");
        let file = File::options().write(true).open(path).expect("/dev/full");
        let mut npz = Npz::new(BufWriter::with_capacity(4096, file));
        let started = npz.zip().start_file("data.npy", opts());
        let written = started
            .map_err(std::io::Error::other)
            .and_then(|()| npz.zip().write_all(&[0u8; 1 << 16]));
        assert!(written.is_err(), "the disk is full");
        let err = npz
            .finish(path)
            .expect_err("completing on a full disk fails");
        assert!(
            matches!(&err, Error::Io { path: p, .. } if p == path),
            "an Io error naming the file: {err}"
        );
        assert_eq!(
            npz.state.load(Ordering::Relaxed),
            GONE,
            "abandoned by the failure"
        );
    }

    #[test]
    fn an_archive_dropped_unfinished_writes_no_directory() {
        let path = std::env::temp_dir().join(format!("quadbatch-npz-drop-{}", std::process::id()));
        let file = File::create(&path).expect("temporary file");
        let mut npz = Npz::new(BufWriter::new(file));
        npz.zip().start_file("data.npy", opts()).expect("start");
        npz.zip().write_all(&[7u8; 1000]).expect("write");
        drop(npz);
        let bytes = std::fs::read(&path).expect("read back");
        std::fs::remove_file(&path).expect("remove");
        let has = |sig: &[u8]| bytes.windows(sig.len()).any(|w| w == sig);
        assert!(has(b"PK\x03\x04"), "the entry's local header was written");
        assert!(
            !has(b"PK\x01\x02") && !has(b"PK\x05\x06"),
            "no central directory after an unfinished archive's drop"
        );
    }
}
