//! Every dataset written matches its schemas/*.json; files that do not are rejected with
//! an error naming the column and the file.

mod common;

use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Array, Float64Array, RecordBatch, StringArray, UInt32Array, UInt8Array};
use arrow::datatypes::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;

use unitedvln::dataset::{self, validate_part};

fn run_tiny(dir: &std::path::Path) -> std::path::PathBuf {
    let p = common::write_pipeline(dir, "tiny.toml", common::TINY);
    let out = dir.join("out");
    common::ok(&common::unitedvln(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]));
    out
}

#[test]
fn written_datasets_match_their_schema_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = run_tiny(dir.path());
    for name in ["episodes", "trajectories", "point_cloud"] {
        let spec = dataset::spec(name).unwrap();
        let parts = unitedvln::inspect::parts(&out.join(name)).unwrap();
        assert_eq!(parts.len(), 1, "{name}");
        for p in parts {
            validate_part(&p, spec).unwrap();
            // Independently of the validator: read the file's schema and compare each column
            // with the JSON text of the schema file.
            let file = std::fs::File::open(&p).unwrap();
            let schema =
                parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().schema().clone();
            let json: serde_json::Value = serde_json::from_str(
                &std::fs::read_to_string(format!("{}/schemas/{name}.json", env!("CARGO_MANIFEST_DIR"))).unwrap(),
            )
            .unwrap();
            let cols = json["columns"].as_array().unwrap();
            assert_eq!(cols.len(), schema.fields().len(), "{name}: column count");
            for (c, f) in cols.iter().zip(schema.fields()) {
                assert_eq!(c["name"].as_str().unwrap(), f.name(), "{name}: column order");
                assert_eq!(c["nullable"].as_bool().unwrap(), f.is_nullable(), "{name}.{}", f.name());
                if let Some(t) = c["type"].as_str() {
                    assert_eq!(t, unitedvln::dataset::schema::type_name(f.data_type()), "{name}.{}", f.name());
                }
            }
            assert_eq!(schema.metadata().get("unitedvln.dataset").map(String::as_str), Some(name));
        }
    }
    // The CLI agrees.
    let o = common::unitedvln(&["schema", "validate", out.join("trajectories").to_str().unwrap()]);
    common::ok(&o);
}

fn write_raw(path: &std::path::Path, fields: Vec<Field>, cols: Vec<ArrayRef>) {
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), cols).unwrap();
    let mut w = ArrowWriter::try_new(std::fs::File::create(path).unwrap(), schema, None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

fn point_cloud_columns(x: ArrayRef, x_type: DataType) -> (Vec<Field>, Vec<ArrayRef>) {
    let f = |n: &str, t: DataType| Field::new(n, t, false);
    let fields = vec![
        f("episode_id", DataType::Utf8),
        f("step", DataType::UInt32),
        f("view", DataType::UInt32),
        f("x", x_type),
        f("y", DataType::Float32),
        f("z", DataType::Float32),
        f("r", DataType::UInt8),
        f("g", DataType::UInt8),
        f("b", DataType::UInt8),
    ];
    let cols: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(vec!["e"])),
        Arc::new(UInt32Array::from(vec![0])),
        Arc::new(UInt32Array::from(vec![0])),
        x,
        Arc::new(Float32Array::from(vec![0.0])),
        Arc::new(Float32Array::from(vec![0.0])),
        Arc::new(UInt8Array::from(vec![0])),
        Arc::new(UInt8Array::from(vec![0])),
        Arc::new(UInt8Array::from(vec![0])),
    ];
    (fields, cols)
}

#[test]
fn a_mistyped_column_is_rejected_naming_column_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.parquet");
    let (fields, cols) = point_cloud_columns(Arc::new(Float64Array::from(vec![0.0])), DataType::Float64);
    write_raw(&p, fields, cols);
    let err = validate_part(&p, dataset::spec("point_cloud").unwrap()).unwrap_err().to_string();
    assert!(err.contains("'x'") && err.contains("bad.parquet") && err.contains("float64"), "{err}");
    // Through the CLI: non-zero exit and the same message.
    let o = common::unitedvln(&["schema", "validate", "--dataset", "point_cloud", p.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("'x'"));
}

#[test]
fn a_missing_column_is_rejected_naming_column_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("short.parquet");
    let (mut fields, mut cols) = point_cloud_columns(Arc::new(Float32Array::from(vec![0.0])), DataType::Float32);
    fields.remove(5);
    cols.remove(5);
    write_raw(&p, fields, cols);
    let err = validate_part(&p, dataset::spec("point_cloud").unwrap()).unwrap_err().to_string();
    assert!(err.contains("missing column 'z'") && err.contains("short.parquet"), "{err}");
}

#[test]
fn nullability_and_extra_columns_are_checked() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("nullable.parquet");
    let (mut fields, cols) = point_cloud_columns(Arc::new(Float32Array::from(vec![0.0])), DataType::Float32);
    fields[4] = Field::new("y", DataType::Float32, true);
    write_raw(&p, fields, cols);
    let err = validate_part(&p, dataset::spec("point_cloud").unwrap()).unwrap_err().to_string();
    assert!(err.contains("'y'") && err.contains("nullable"), "{err}");

    let p = dir.path().join("extra.parquet");
    let (mut fields, mut cols) = point_cloud_columns(Arc::new(Float32Array::from(vec![0.0])), DataType::Float32);
    fields.push(Field::new("w", DataType::Float32, false));
    cols.push(Arc::new(Float32Array::from(vec![1.0])));
    write_raw(&p, fields, cols);
    let err = validate_part(&p, dataset::spec("point_cloud").unwrap()).unwrap_err().to_string();
    assert!(err.contains("unexpected column 'w'"), "{err}");
}

#[test]
fn schema_files_parse_and_list() {
    for s in dataset::schema::all() {
        assert!(s.version >= 1);
        assert!(!s.sort_key.is_empty());
        for k in &s.sort_key {
            assert!(s.column(k).is_some(), "{}: sort key {k} is a column", s.dataset);
        }
    }
    let o = common::unitedvln(&["schema", "show", "trajectories"]);
    common::ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("\"candidates\""));
}
