//! The Parquet writer of a recording (`trajectories.parquet`): the schema and writer
//! properties, and each block as one row group, its column chunks encoded in parallel.

use super::writer::{DatasetWriter, Kind, Src};
use super::{Column, DrawColumn, DrawKind, RAW_STATUS, RawBlock, RecordPlan, raw_width};
use crate::error::{Error, Result};
use crate::scenario::RecordCompression;
use arrow_schema::{DataType, Field, Schema};
use bytes::Bytes;
use parquet::arrow::ArrowSchemaConverter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::column::writer::{ColumnCloseResult, ColumnWriter, get_column_writer};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::{SerializedFileWriter, SerializedPageWriter, TrackedWrite};
use rayon::prelude::*;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;
use std::sync::Arc;

/// The compression of `r`'s Parquet pages; a bad zstd level is an error (checked for either
/// format, before the file exists).
pub(super) fn compression(r: &RecordPlan) -> Result<Compression> {
    Ok(match r.compression {
        RecordCompression::Zstd => {
            Compression::ZSTD(ZstdLevel::try_new(r.zstd_level).map_err(|_| {
                Error::invalid("record.zstd_level", r.zstd_level, "not a zstd level")
            })?)
        }
        RecordCompression::Lz4 => Compression::LZ4_RAW,
        RecordCompression::None => Compression::UNCOMPRESSED,
    })
}

/// The Parquet file of a new writer: its schema (the index columns, the f32 columns `cols`, the
/// per-drone columns `draw_cols`), properties and metadata, and the per-drone values
/// `draw_rows` of `drones` for the rows of step 0.
#[allow(
    clippy::too_many_arguments,
    reason = "the header DatasetWriter::create builds once for either format"
)]
pub(super) fn create(
    file: BufWriter<File>,
    tmp: &Path,
    compression: Compression,
    cols: &[Column],
    draw_cols: &[DrawColumn],
    draw_rows: &[Vec<Option<f64>>],
    drones: &[u64],
    meta_text: String,
) -> Result<Kind> {
    let mut fields = vec![
        Field::new("step", DataType::UInt32, false),
        Field::new("time_s", DataType::Float64, false),
        Field::new("drone", DataType::UInt32, false),
        Field::new("status", DataType::UInt8, false),
    ];
    for c in cols {
        fields.push(Field::new(&c.name, DataType::Float32, false));
    }
    // Nullable: only the rows of step 0 carry them.
    for c in draw_cols {
        let t = match c.kind {
            DrawKind::Real => DataType::Float64,
            DrawKind::Rotor => DataType::UInt8,
            DrawKind::Step => DataType::UInt32,
        };
        fields.push(Field::new(&c.name, t, true));
    }
    let schema = Arc::new(Schema::new(fields));
    // Floats as byte-stream-split pages: zstd then finds the exponents' redundancy;
    // dictionaries would be tried and dropped on every page of floats.
    // Index columns: step, drone and status as delta-packed integers (constant or
    // counting runs pack to a few bits a row, cheaper to encode than a dictionary's
    // hashing), time like the floats.
    let index = |p: parquet::file::properties::WriterPropertiesBuilder, name: &str| {
        let col = parquet::schema::types::ColumnPath::from(name);
        let enc = match name {
            "time_s" => parquet::basic::Encoding::BYTE_STREAM_SPLIT,
            _ => parquet::basic::Encoding::DELTA_BINARY_PACKED,
        };
        p.set_column_encoding(col, enc)
    };
    // Pages bounded by their size alone (1 MiB), not also by parquet's default of
    // 20 000 rows: that limit serves page indexes, which these columns do not get
    // (statistics per chunk at most), and zstd compresses a byte-stream-split page
    // better the longer its planes are.
    let props = WriterProperties::builder()
        .set_compression(compression)
        .set_dictionary_enabled(false)
        .set_data_page_row_count_limit(usize::MAX);
    let props = ["step", "time_s", "drone", "status"]
        .into_iter()
        .fold(props, index)
        .set_statistics_enabled(EnabledStatistics::Chunk)
        .set_key_value_metadata(Some(vec![KeyValue::new(
            "quadbatch".to_string(),
            meta_text,
        )]));
    // Chunk statistics where readers filter (step, time, drone, status); on the
    // float columns they cost ~20 % of the writer's time and serve little.
    let props = cols
        .iter()
        .fold(props, |p, c| {
            let col = parquet::schema::types::ColumnPath::from(c.name.as_str());
            p.set_column_encoding(col.clone(), parquet::basic::Encoding::BYTE_STREAM_SPLIT)
                .set_column_statistics_enabled(col, EnabledStatistics::None)
        })
        .build();
    let props = Arc::new(props);
    let pschema = ArrowSchemaConverter::new()
        .with_coerce_types(props.coerce_types())
        .convert(&schema)
        .map_err(|e| parquet_io(tmp, e))?;
    let writer = SerializedFileWriter::new(file, pschema.root_schema_ptr(), props.clone())
        .map_err(|e| parquet_io(tmp, e))?;
    // Plans hold at most 2^32 - 1 drones.
    let drone = drones.iter().map(|&d| d as u32 as i32).collect();
    let draws = (0..draw_cols.len())
        .map(|c| draw_rows.iter().map(|row| row[c]).collect())
        .collect();
    Ok(Kind::Parquet {
        writer: Box::new(writer),
        props,
        drone,
        draws,
        chunks: Vec::new(),
    })
}

/// An encoded column chunk in memory, lent to the row group's `append_column` so that its
/// buffer stays ours for the next row group (`Bytes` would take it).
struct Chunk<'a>(&'a [u8]);

impl parquet::file::reader::Length for Chunk<'_> {
    fn len(&self) -> u64 {
        self.0.len() as u64
    }
}

impl<'a> parquet::file::reader::ChunkReader for Chunk<'a> {
    type T = &'a [u8];

    fn get_read(&self, start: u64) -> parquet::errors::Result<&'a [u8]> {
        self.0
            .get(start as usize..)
            .ok_or_else(|| parquet::errors::ParquetError::EOF(format!("chunk offset {start}")))
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        let at = start as usize;
        self.0
            .get(at..at.saturating_add(length))
            .map(Bytes::copy_from_slice)
            .ok_or_else(|| {
                parquet::errors::ParquetError::EOF(format!("chunk range {start}+{length}"))
            })
    }
}

/// A Parquet error as the library's error on `path`.
pub(super) fn parquet_io(path: &Path, e: parquet::errors::ParquetError) -> Error {
    // Disk full and permission errors surface as the operating system's error on the path.
    if let parquet::errors::ParquetError::External(inner) = e {
        return match inner.downcast::<std::io::Error>() {
            Ok(io) => Error::io(path, *io),
            Err(other) => Error::Json {
                path: path.to_path_buf(),
                reason: format!("parquet: {other}"),
            },
        };
    }
    Error::Json {
        path: path.to_path_buf(),
        reason: format!("parquet: {e}"),
    }
}

impl DatasetWriter {
    /// Writes block `b` (its length checked by [`DatasetWriter::write`]) as one row group.
    pub(super) fn write_parquet(&mut self, b: RawBlock) -> Result<Vec<f32>> {
        let raw = raw_width(self.model);
        let n = self.drones.len();
        let s = b.samples as usize;
        let total = s * n;
        // Parquet. Copies go straight from the block into the column writers; the derived
        // columns through pieces computed in parallel.
        let pieces = match self.derived.is_empty() {
            true => Vec::new(),
            false => self.convert(&b),
        };
        let nd = self.model.state_dim();
        let (every, dt, first) = (self.every, self.dt, b.first);
        let step_of = |k: usize| (first + k as u32) * every;
        let Kind::Parquet {
            writer,
            props,
            drone,
            draws,
            chunks,
        } = &mut self.kind
        else {
            unreachable!("NPY rows are written by write_npz")
        };
        let src = &self.src;
        let data = &b.data;
        let run = |k: usize, f: usize| &data[(k * raw + f) * n..][..n];
        let status: Vec<i32> = (0..s)
            .flat_map(|k| run(k, nd + RAW_STATUS).iter())
            .map(|&x| x as i32)
            .collect();
        // Every column chunk of the row group encoded in parallel into memory, straight from
        // the block's runs of one sample (or the pieces' column slices): typed column writers
        // take the slices as they are, where Arrow arrays would first gather every value
        // through an index vector.
        let descr = writer.schema_descr();
        let tmp = self.tmp.path();
        // None yet at the first block (or lost by an earlier error): those start empty.
        let mut bufs = std::mem::take(chunks);
        let first_draw = 4 + self.ncols;
        bufs.resize_with(first_draw + draws.len(), Vec::new);
        let draws = &*draws;
        // Only the block of sample 0 (step 0) carries the per-drone values, on its first `n`
        // rows; every other row holds nulls, one definition level each.
        let nulls = vec![0i16; n];
        let encoded = bufs
            .into_par_iter()
            .enumerate()
            .map(
                |(c, mut buf)| -> parquet::errors::Result<(Vec<u8>, ColumnCloseResult)> {
                    // Room for the chunk uncompressed: growing by doubling would copy it again.
                    let width = if c == 1 { 8 } else { 4 };
                    buf.clear();
                    buf.reserve(total * width + (64 << 10));
                    let mut sink = TrackedWrite::new(buf);
                    let close = {
                        let pages = Box::new(SerializedPageWriter::new(&mut sink));
                        let mut w = get_column_writer(descr.column(c), props.clone(), pages);
                        match (c, &mut w) {
                            (c, w) if c >= first_draw => {
                                let v = &draws[c - first_draw];
                                let k0 = match first {
                                    0 => {
                                        let def: Vec<i16> =
                                            v.iter().map(|x| i16::from(x.is_some())).collect();
                                        let present = v.iter().flatten();
                                        match w {
                                            ColumnWriter::DoubleColumnWriter(w) => {
                                                let x: Vec<f64> = present.copied().collect();
                                                w.write_batch(&x, Some(&def), None)?;
                                            }
                                            ColumnWriter::Int32ColumnWriter(w) => {
                                                // Rotor (UInt8) or step (UInt32) as INT32 bits.
                                                let x: Vec<i32> =
                                                    present.map(|&x| x as u32 as i32).collect();
                                                w.write_batch(&x, Some(&def), None)?;
                                            }
                                            _ => unreachable!("the schema built in create"),
                                        }
                                        1
                                    }
                                    _ => 0,
                                };
                                for _ in k0..s {
                                    match w {
                                        ColumnWriter::DoubleColumnWriter(w) => {
                                            w.write_batch(&[], Some(&nulls), None)?;
                                        }
                                        ColumnWriter::Int32ColumnWriter(w) => {
                                            w.write_batch(&[], Some(&nulls), None)?;
                                        }
                                        _ => unreachable!("the schema built in create"),
                                    }
                                }
                            }
                            (0, ColumnWriter::Int32ColumnWriter(w)) => {
                                // UInt32 as its INT32 bit pattern, as Parquet stores it.
                                for k in 0..s {
                                    w.write_batch(&vec![step_of(k) as i32; n], None, None)?;
                                }
                            }
                            (1, ColumnWriter::DoubleColumnWriter(w)) => {
                                for k in 0..s {
                                    w.write_batch(&vec![step_of(k) as f64 * dt; n], None, None)?;
                                }
                            }
                            (2, ColumnWriter::Int32ColumnWriter(w)) => {
                                for _ in 0..s {
                                    w.write_batch(drone, None, None)?;
                                }
                            }
                            (3, ColumnWriter::Int32ColumnWriter(w)) => {
                                w.write_batch(&status, None, None)?;
                            }
                            (_, ColumnWriter::FloatColumnWriter(w)) => match src[c - 4] {
                                Src::Raw(f) => {
                                    for k in 0..s {
                                        w.write_batch(run(k, f), None, None)?;
                                    }
                                }
                                Src::Neg(f) => {
                                    let mut v = vec![0f32; n];
                                    for k in 0..s {
                                        v.iter_mut().zip(run(k, f)).for_each(|(o, &x)| *o = -x);
                                        w.write_batch(&v, None, None)?;
                                    }
                                }
                                Src::Derived(i) => {
                                    for p in &pieces {
                                        let v = &p.values[i * p.len..(i + 1) * p.len];
                                        w.write_batch(v, None, None)?;
                                    }
                                }
                            },
                            _ => unreachable!("the schema built in create"),
                        }
                        w.close()?
                    };
                    Ok((sink.into_inner()?, close))
                },
            )
            .collect::<parquet::errors::Result<Vec<_>>>()
            .map_err(|e| parquet_io(tmp, e))?;
        drop(pieces);
        let mut rg = writer.next_row_group().map_err(|e| parquet_io(tmp, e))?;
        for (buf, close) in encoded {
            rg.append_column(&Chunk(&buf), close)
                .map_err(|e| parquet_io(tmp, e))?;
            chunks.push(buf);
        }
        rg.close().map_err(|e| parquet_io(tmp, e))?;
        self.rows += total as u64;
        Ok(b.data)
    }
}
