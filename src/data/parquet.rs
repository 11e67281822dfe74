//! Arrow schemas and Parquet part files of the three tables. Column names are the public
//! interface of the dataset (documented in `docs/dataset.md`): add columns, never rename them.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, BooleanArray, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;

use super::dataset::write_atomic;
use crate::data::records::{RolloutRecord, Status, Trace, UavRecord};
use crate::error::{Error, Result};

fn u32_col(v: impl IntoIterator<Item = u32>) -> ArrayRef {
    Arc::new(UInt32Array::from_iter_values(v))
}
fn u64_col(v: impl IntoIterator<Item = u64>) -> ArrayRef {
    Arc::new(UInt64Array::from_iter_values(v))
}
fn f64_col(v: impl IntoIterator<Item = f64>) -> ArrayRef {
    Arc::new(Float64Array::from_iter_values(v))
}
fn str_col<'a>(v: impl IntoIterator<Item = &'a str>) -> ArrayRef {
    Arc::new(StringArray::from_iter_values(v))
}

fn field(name: &str, t: DataType) -> Field {
    Field::new(name, t, false)
}

/// Schema of `rollouts/`. The metric columns are null for a rollout that went non-finite
/// (docs/dataset.md).
pub fn rollouts_schema() -> Schema {
    use DataType::*;
    let metric = |name: &str, t: DataType| Field::new(name, t, true);
    Schema::new(vec![
        field("point", UInt32),
        field("rollout", UInt32),
        field("seed", UInt64),
        field("backend", Utf8),
        field("precision", Utf8),
        field("status", Utf8),
        field("steps_completed", UInt64),
        metric("min_separation_m", Float64),
        metric("collisions", UInt32),
        metric("safety_violations", UInt32),
        metric("min_obstacle_clearance_m", Float64),
        metric("obstacle_hits", UInt32),
        metric("obstacle_violations", UInt32),
        metric("recovery_time_s", Float64),
        metric("formation_error_final_m", Float64),
        metric("formation_error_rms_m", Float64),
        metric("formation_error_max_m", Float64),
        metric("control_effort", Float64),
        metric("collisions_at_start", UInt32),
        metric("safety_violations_at_start", UInt32),
        metric("obstacle_hits_at_start", UInt32),
        metric("obstacle_violations_at_start", UInt32),
        field("initial_redraws", UInt32),
        field("obstacle_redraws", UInt32),
        field("stage", UInt32),
        field("replicate", UInt32),
        field("weight", Float64),
        field("log_weight", Float64),
        field("counted", Boolean),
    ])
}

/// Schema of `uavs/` (metrics null for a rollout that went non-finite).
pub fn uavs_schema() -> Schema {
    use DataType::*;
    Schema::new(vec![
        field("point", UInt32),
        field("rollout", UInt32),
        field("uav", UInt32),
        Field::new("min_separation_m", Float64, true),
        Field::new("control_effort", Float64, true),
        Field::new("max_speed_deviation_mps", Float64, true),
    ])
}

/// Schema of `traces/`.
pub fn traces_schema() -> Schema {
    use DataType::*;
    let mut f = vec![
        field("point", UInt32),
        field("rollout", UInt32),
        field("uav", UInt32),
        field("t_s", Float64),
    ];
    for n in [
        "x_m",
        "y_m",
        "z_m",
        "vx_mps",
        "vy_mps",
        "vz_mps",
        "speed_mps",
        "pitch_deg",
        "heading_deg",
    ] {
        f.push(field(n, Float64));
    }
    f.push(field("formation_error_m", Float64));
    f.push(field("reference_deviation_m", Float64));
    Schema::new(f)
}

/// The `rollouts/` rows as a batch: a non-finite rollout's metrics null.
pub fn rollouts_batch(rows: &[&RolloutRecord]) -> RecordBatch {
    let ok = |r: &RolloutRecord| r.status == Status::Ok;
    // Where every rollout is finite (nearly always), the metric columns have no nulls and are
    // written without a validity buffer.
    let all_ok = rows.iter().all(|r| ok(r));
    let f = |get: fn(&RolloutRecord) -> f64| -> ArrayRef {
        if all_ok {
            return f64_col(rows.iter().map(|r| get(r)));
        }
        Arc::new(
            rows.iter()
                .map(|r| ok(r).then(|| get(r)))
                .collect::<Float64Array>(),
        )
    };
    let u = |get: fn(&RolloutRecord) -> u32| -> ArrayRef {
        if all_ok {
            return u32_col(rows.iter().map(|r| get(r)));
        }
        Arc::new(
            rows.iter()
                .map(|r| ok(r).then(|| get(r)))
                .collect::<UInt32Array>(),
        )
    };
    let cols: Vec<ArrayRef> = vec![
        u32_col(rows.iter().map(|r| r.point)),
        u32_col(rows.iter().map(|r| r.rollout)),
        u64_col(rows.iter().map(|r| r.seed)),
        str_col(rows.iter().map(|r| r.backend.as_str())),
        str_col(rows.iter().map(|r| r.precision.as_str())),
        str_col(rows.iter().map(|r| r.status.as_str())),
        u64_col(rows.iter().map(|r| r.steps_completed)),
        f(|r| r.min_separation_m),
        u(|r| r.collisions),
        u(|r| r.safety_violations),
        Arc::new(
            rows.iter()
                .map(|r| r.min_obstacle_clearance_m.filter(|_| ok(r)))
                .collect::<Float64Array>(),
        ),
        u(|r| r.obstacle_hits),
        u(|r| r.obstacle_violations),
        Arc::new(
            rows.iter()
                .map(|r| r.recovery_time_s.filter(|_| ok(r)))
                .collect::<Float64Array>(),
        ),
        f(|r| r.formation_error_final_m),
        f(|r| r.formation_error_rms_m),
        f(|r| r.formation_error_max_m),
        f(|r| r.control_effort),
        u(|r| r.at_start.collisions),
        u(|r| r.at_start.safety_violations),
        u(|r| r.at_start.obstacle_hits),
        u(|r| r.at_start.obstacle_violations),
        u32_col(rows.iter().map(|r| r.initial_redraws)),
        u32_col(rows.iter().map(|r| r.obstacle_redraws)),
        u32_col(rows.iter().map(|r| r.weighting.stage)),
        u32_col(rows.iter().map(|r| r.weighting.replicate)),
        f64_col(rows.iter().map(|r| r.weighting.log_weight.exp())),
        f64_col(rows.iter().map(|r| r.weighting.log_weight)),
        Arc::new(
            rows.iter()
                .map(|r| Some(r.weighting.counted))
                .collect::<BooleanArray>(),
        ),
    ];
    RecordBatch::try_new(Arc::new(rollouts_schema()), cols).expect("columns match the schema")
}

/// The `uavs/` rows as a batch (metrics null for a rollout that went non-finite).
pub fn uavs_batch(rows: &[&UavRecord]) -> RecordBatch {
    let all_finite = rows.iter().all(|r| r.finite);
    let f = |get: fn(&UavRecord) -> f64| -> ArrayRef {
        if all_finite {
            return f64_col(rows.iter().map(|r| get(r)));
        }
        Arc::new(
            rows.iter()
                .map(|r| r.finite.then(|| get(r)))
                .collect::<Float64Array>(),
        )
    };
    let cols: Vec<ArrayRef> = vec![
        u32_col(rows.iter().map(|r| r.point)),
        u32_col(rows.iter().map(|r| r.rollout)),
        u32_col(rows.iter().map(|r| r.uav)),
        f(|r| r.min_separation_m),
        f(|r| r.control_effort),
        f(|r| r.max_speed_deviation_mps),
    ];
    RecordBatch::try_new(Arc::new(uavs_schema()), cols).expect("columns match the schema")
}

/// A trace as a batch.
pub fn traces_batch(t: &Trace) -> RecordBatch {
    let c = |v: &Vec<f64>| f64_col(v.iter().copied());
    let cols: Vec<ArrayRef> = vec![
        u32_col(t.point.iter().copied()),
        u32_col(t.rollout.iter().copied()),
        u32_col(t.uav.iter().copied()),
        c(&t.t),
        c(&t.pos[0]),
        c(&t.pos[1]),
        c(&t.pos[2]),
        c(&t.vel[0]),
        c(&t.vel[1]),
        c(&t.vel[2]),
        c(&t.speed),
        c(&t.pitch_deg),
        c(&t.heading_deg),
        c(&t.formation_error_m),
        c(&t.reference_deviation_m),
    ];
    RecordBatch::try_new(Arc::new(traces_schema()), cols).expect("columns match the schema")
}

/// Whether nearly every value of an integer column (15 in 16) repeats the one before.
fn mostly_runs(array: &ArrayRef) -> bool {
    fn runs<T: PartialEq>(v: &[T]) -> bool {
        16 * v.windows(2).filter(|w| w[0] == w[1]).count() >= 15 * v.len().saturating_sub(1)
    }
    let any = array.as_any();
    if let Some(a) = any.downcast_ref::<UInt32Array>() {
        runs(a.values())
    } else if let Some(a) = any.downcast_ref::<UInt64Array>() {
        runs(a.values())
    } else if let Some(a) = any.downcast_ref::<arrow_array::Int32Array>() {
        runs(a.values())
    } else if let Some(a) = any.downcast_ref::<arrow_array::Int64Array>() {
        runs(a.values())
    } else {
        false
    }
}

/// Writes one batch as a zstd-compressed Parquet file with key-value metadata, atomically.
pub fn write_parquet(path: &Path, batch: &RecordBatch, metadata: &[(String, String)]) -> Result<()> {
    let werr = |e: parquet::errors::ParquetError| Error::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(
            ZstdLevel::try_new(3).expect("valid zstd level"),
        ))
        .set_key_value_metadata(Some(
            metadata
                .iter()
                .map(|(k, v)| KeyValue::new(k.clone(), v.clone()))
                .collect(),
        ));
    // Measured values are all but unique: a dictionary of them is hashed value by value and
    // ends larger than the values. Their bytes split into planes (sign and exponent apart from
    // the mantissa) are what zstd can shorten.
    // Integers are counters and indices: runs of one value (a point, an event count that is
    // mostly 0) or steps of one (rollout and replicate indices, unique in a file). Neither is
    // worth a dictionary, which hashes every value. Runs are left plain for zstd, which
    // shortens a run for less than bit-packing its deltas costs; indices that change from row
    // to row take deltas bit-packed, a few bits a value where zstd would keep about half.
    for (field, array) in batch.schema().fields().iter().zip(batch.columns()) {
        let col = ColumnPath::from(field.name().as_str());
        let encoding = match field.data_type() {
            DataType::Float32 | DataType::Float64 => Encoding::BYTE_STREAM_SPLIT,
            DataType::Int32 | DataType::Int64 | DataType::UInt32 | DataType::UInt64 => {
                if mostly_runs(array) {
                    Encoding::PLAIN
                } else {
                    Encoding::DELTA_BINARY_PACKED
                }
            }
            _ => continue,
        };
        props = props
            .set_column_dictionary_enabled(col.clone(), false)
            .set_column_encoding(col, encoding);
    }
    let props = props.build();
    write_atomic(path, |f| {
        let mut w = ArrowWriter::try_new(f, batch.schema(), Some(props)).map_err(werr)?;
        w.write(batch).map_err(werr)?;
        w.close().map_err(werr)?;
        Ok(())
    })
}

/// Arrow type of a swept key's column: numbers → Float64, booleans → Boolean, strings (or a mix
/// of kinds, such as `iapf.k = [0.0061, "auto"]`) → Utf8.
pub fn sweep_column_type<'a>(values: impl IntoIterator<Item = &'a toml::Value>) -> DataType {
    let mut kinds = values.into_iter().map(|v| match v {
        toml::Value::Float(_) | toml::Value::Integer(_) => DataType::Float64,
        toml::Value::Boolean(_) => DataType::Boolean,
        _ => DataType::Utf8,
    });
    let first = kinds.next().unwrap_or(DataType::Utf8);
    if kinds.all(|k| k == first) {
        first
    } else {
        DataType::Utf8
    }
}

/// `batch` with one constant column per swept key (named by its dotted path) appended.
pub fn with_sweep_columns(batch: RecordBatch, columns: &[(String, DataType, toml::Value)]) -> RecordBatch {
    let n = batch.num_rows();
    let mut fields: Vec<Field> = batch
        .schema()
        .fields()
        .iter()
        .map(|f| f.as_ref().clone())
        .collect();
    let mut cols: Vec<ArrayRef> = batch.columns().to_vec();
    for (name, t, v) in columns {
        fields.push(field(name, t.clone()));
        cols.push(match (t, v) {
            (DataType::Float64, toml::Value::Float(x)) => f64_col(std::iter::repeat_n(*x, n)),
            (DataType::Float64, toml::Value::Integer(x)) => f64_col(std::iter::repeat_n(*x as f64, n)),
            (DataType::Boolean, toml::Value::Boolean(b)) => {
                Arc::new(arrow_array::BooleanArray::from(vec![*b; n]))
            }
            (_, v) => {
                let s = crate::model::sweep::show(v);
                str_col(std::iter::repeat_n(s.as_str(), n))
            }
        });
    }
    RecordBatch::try_new(Arc::new(Schema::new(fields)), cols).expect("columns match the schema")
}

/// The key-value metadata of a Parquet file (None if it cannot be read as Parquet).
pub fn read_metadata(path: &Path) -> Option<Vec<(String, String)>> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let f = std::fs::File::open(path).ok()?;
    let r = SerializedFileReader::new(f).ok()?;
    Some(key_values(r.metadata().file_metadata()))
}

/// The key-value metadata of a file's footer as (key, value) pairs (a key without a value maps
/// to "").
pub fn key_values(meta: &parquet::file::metadata::FileMetaData) -> Vec<(String, String)> {
    meta.key_value_metadata()
        .map(|kv| {
            kv.iter()
                .map(|e| (e.key.clone(), e.value.clone().unwrap_or_default()))
                .collect()
        })
        .unwrap_or_default()
}

/// The number of rows of a Parquet file, from its footer (None if it cannot be read).
pub fn parquet_rows(path: &Path) -> Option<i64> {
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let r = SerializedFileReader::new(std::fs::File::open(path).ok()?).ok()?;
    Some(r.metadata().file_metadata().num_rows())
}

#[cfg(test)]
mod tests {
    use super::*;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    use parquet::file::reader::{FileReader, SerializedFileReader};

    fn record(rollout: u32, status: Status) -> RolloutRecord {
        RolloutRecord {
            point: 0,
            rollout,
            seed: 1,
            backend: crate::data::records::Backend::Cpu,
            precision: crate::model::Precision::F64,
            status,
            steps_completed: 50,
            min_separation_m: 1.5 + f64::from(rollout),
            collisions: rollout % 2,
            safety_violations: 3,
            min_obstacle_clearance_m: rollout.is_multiple_of(3).then_some(2.0),
            obstacle_hits: 0,
            obstacle_violations: 0,
            at_start: Default::default(),
            initial_redraws: 0,
            obstacle_redraws: 0,
            recovery_time_s: Some(0.5),
            formation_error_final_m: 0.1,
            formation_error_rms_m: 0.2,
            formation_error_max_m: 0.3,
            control_effort: 4.0,
            weighting: crate::data::records::Weighting::plain(rollout),
        }
    }

    #[test]
    fn metric_columns_are_null_exactly_where_a_rollout_is_not_finite() {
        let col = |b: &RecordBatch, name: &str| b.column(b.schema().index_of(name).unwrap()).clone();
        // All finite: no nulls, and no validity buffer, except where a value is absent.
        let rows: Vec<RolloutRecord> = (0..6).map(|r| record(r, Status::Ok)).collect();
        let b = rollouts_batch(&rows.iter().collect::<Vec<_>>());
        for name in [
            "min_separation_m",
            "collisions",
            "formation_error_rms_m",
            "collisions_at_start",
        ] {
            let c = col(&b, name);
            assert!(
                c.nulls().is_none(),
                "{name}: no validity buffer where every row is finite"
            );
        }
        let clearance = col(&b, "min_obstacle_clearance_m");
        let valid: Vec<bool> = (0..6).map(|i| clearance.is_valid(i)).collect();
        assert_eq!(
            valid,
            [true, false, false, true, false, false],
            "clearance null where absent"
        );
        let sep = col(&b, "min_separation_m");
        let sep = sep.as_any().downcast_ref::<Float64Array>().unwrap();
        assert_eq!(
            sep.values().to_vec(),
            (0..6).map(|r| 1.5 + f64::from(r)).collect::<Vec<_>>()
        );
        // One non-finite rollout: its metrics are null, the others' are kept.
        let mut rows = rows;
        rows[4].status = Status::Nonfinite;
        let b = rollouts_batch(&rows.iter().collect::<Vec<_>>());
        for name in [
            "min_separation_m",
            "collisions",
            "recovery_time_s",
            "control_effort",
            "obstacle_hits_at_start",
        ] {
            let c = col(&b, name);
            let valid: Vec<bool> = (0..6).map(|i| c.is_valid(i)).collect();
            assert_eq!(valid, [true, true, true, true, false, true], "{name}");
        }
        let c = col(&b, "collisions");
        let c = c.as_any().downcast_ref::<UInt32Array>().unwrap();
        assert_eq!(
            (c.value(3), c.value(5)),
            (1, 1),
            "the finite rows keep their values"
        );
        for name in ["rollout", "steps_completed", "weight"] {
            assert_eq!(col(&b, name).null_count(), 0, "{name} is never null");
        }
        // The uavs table likewise.
        let uav = |rollout: u32, finite: bool| UavRecord {
            point: 0,
            rollout,
            uav: 1,
            min_separation_m: 2.0,
            control_effort: 1.0,
            max_speed_deviation_mps: 0.5,
            finite,
        };
        let all: Vec<UavRecord> = (0..4).map(|r| uav(r, true)).collect();
        let b = uavs_batch(&all.iter().collect::<Vec<_>>());
        assert!(col(&b, "control_effort").nulls().is_none());
        let mixed: Vec<UavRecord> = (0..4).map(|r| uav(r, r != 2)).collect();
        let b = uavs_batch(&mixed.iter().collect::<Vec<_>>());
        let c = col(&b, "max_speed_deviation_mps");
        assert_eq!(
            (0..4).map(|i| c.is_valid(i)).collect::<Vec<_>>(),
            [true, true, false, true]
        );
    }

    #[test]
    fn columns_are_encoded_by_type_and_read_back_exactly() {
        let dir = std::env::temp_dir().join(format!("fmc-parquet-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.parquet");
        let values: Vec<f64> = (0..5000).map(|i| (f64::from(i) * 0.37).sin() * 1e3).collect();
        let n = values.len() as u32;
        // Indices that step by one, a constant, counts that are mostly 0, seeds across the
        // whole u64 range (their deltas wrap), and a string.
        let rollout: Vec<u32> = (0..n).map(|i| 1_000_000 + i).collect();
        let count: Vec<u32> = (0..n).map(|i| if i % 97 == 0 { i % 5 } else { 0 }).collect();
        let seed: Vec<u64> = (0..u64::from(n))
            .map(|i| i.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (u64::MAX - i))
            .collect();
        let schema = Schema::new(vec![
            Field::new("x", DataType::Float64, false),
            Field::new("point", DataType::UInt32, false),
            Field::new("rollout", DataType::UInt32, false),
            Field::new("count", DataType::UInt32, false),
            Field::new("seed", DataType::UInt64, false),
            Field::new("status", DataType::Utf8, false),
        ]);
        let cols: Vec<ArrayRef> = vec![
            Arc::new(Float64Array::from(values.clone())),
            Arc::new(UInt32Array::from(vec![7u32; values.len()])),
            Arc::new(UInt32Array::from(rollout.clone())),
            Arc::new(UInt32Array::from(count.clone())),
            Arc::new(UInt64Array::from(seed.clone())),
            Arc::new(StringArray::from(vec!["ok"; values.len()])),
        ];
        let batch = RecordBatch::try_new(Arc::new(schema), cols).unwrap();
        write_parquet(&path, &batch, &[]).unwrap();
        let reader = SerializedFileReader::new(std::fs::File::open(&path).unwrap()).unwrap();
        let group = reader.metadata().row_group(0);
        let has = |c: usize, e: Encoding| group.column(c).encodings().any(|x| x == e);
        assert!(
            has(0, Encoding::BYTE_STREAM_SPLIT),
            "the floats are split into byte planes"
        );
        // Runs (the constant point, the mostly-0 count) are left plain for zstd; values that
        // change from row to row (the indices, the seeds) take deltas.
        for (c, e) in [
            (1, Encoding::PLAIN),
            (2, Encoding::DELTA_BINARY_PACKED),
            (3, Encoding::PLAIN),
            (4, Encoding::DELTA_BINARY_PACKED),
        ] {
            assert!(
                has(c, e),
                "column {c}, {e:?} expected: {:?}",
                group.column(c).encodings().collect::<Vec<_>>()
            );
        }
        for c in 0..=4 {
            assert_eq!(
                group.column(c).dictionary_page_offset(),
                None,
                "column {c} has a dictionary"
            );
        }
        assert!(
            group.column(5).dictionary_page_offset().is_some(),
            "strings keep their dictionary"
        );
        // A run of indices, and runs of one value, take well under a byte a value.
        for c in 1..=3 {
            assert!(
                group.column(c).compressed_size() < i64::from(n) / 4,
                "column {c}: {} bytes for {n} values",
                group.column(c).compressed_size()
            );
        }
        let back = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&path).unwrap())
            .unwrap()
            .with_batch_size(values.len())
            .build()
            .unwrap()
            .next()
            .unwrap()
            .unwrap();
        assert_eq!(back.num_rows(), values.len());
        let got = back.column(0).as_any().downcast_ref::<Float64Array>().unwrap();
        assert!(
            got.values()
                .iter()
                .zip(&values)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
        let u32s = |c: usize| {
            back.column(c)
                .as_any()
                .downcast_ref::<UInt32Array>()
                .unwrap()
                .values()
                .to_vec()
        };
        assert!(u32s(1) == vec![7u32; values.len()], "point");
        assert!(u32s(2) == rollout, "rollout");
        assert!(u32s(3) == count, "count");
        let got_seed = back.column(4).as_any().downcast_ref::<UInt64Array>().unwrap();
        assert!(got_seed.values().to_vec() == seed, "seed");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
