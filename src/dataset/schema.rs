//! Dataset schemas: the versioned JSON files under `schemas/` are the single source of the
//! column names, types and nullability. Writers build their Arrow schema from them and
//! every file read back is checked against them.

use std::sync::{Arc, OnceLock};

use anyhow::{anyhow, bail, Context, Result};
use arrow::datatypes::{DataType, Field, Fields, Schema};
use serde_json::Value;

/// The embedded schema files, by dataset name.
const SCHEMA_FILES: &[(&str, &str)] = &[
    ("episodes", include_str!("../../schemas/episodes.json")),
    ("trajectories", include_str!("../../schemas/trajectories.json")),
    ("point_cloud", include_str!("../../schemas/point_cloud.json")),
    ("primitives", include_str!("../../schemas/primitives.json")),
    ("gaussians", include_str!("../../schemas/gaussians.json")),
    ("renders", include_str!("../../schemas/renders.json")),
    ("quality", include_str!("../../schemas/quality.json")),
    ("splat_views", include_str!("../../schemas/splat_views.json")),
    ("feature_cloud", include_str!("../../schemas/feature_cloud.json")),
    ("clip_targets", include_str!("../../schemas/clip_targets.json")),
    ("embeddings", include_str!("../../schemas/embeddings.json")),
    ("future_nodes", include_str!("../../schemas/future_nodes.json")),
];

#[derive(Debug, Clone)]
pub struct ColumnSpec {
    pub name: String,
    pub data_type: DataType,
    pub nullable: bool,
    pub description: String,
    /// The setting that writes this column (`"optional": "render.feature_maps"` in the
    /// schema file): without it the column is absent, so files written at the defaults keep
    /// the bytes they had before the column existed. Columns of one setting come together.
    pub optional: Option<String>,
}

#[derive(Debug, Clone)]
pub struct DatasetSpec {
    pub dataset: String,
    pub version: u32,
    pub description: String,
    pub sort_key: Vec<String>,
    pub columns: Vec<ColumnSpec>,
    /// The JSON text as shipped.
    pub source: &'static str,
}

impl DatasetSpec {
    /// The Arrow schema, with the dataset name and schema version in its metadata.
    pub fn arrow_schema(&self) -> Arc<Schema> {
        self.arrow_schema_sized(&[])
    }

    /// The Arrow schema with the sizes of `"size": "any"` columns filled in (optional columns
    /// left out).
    pub fn arrow_schema_sized(&self, sizes: &[(&str, i32)]) -> Arc<Schema> {
        self.arrow_schema_with(sizes, &[])
    }

    /// As [`DatasetSpec::arrow_schema_sized`], with the optional columns of the settings in
    /// `optional` (e.g. `render.feature_maps`).
    pub fn arrow_schema_with(&self, sizes: &[(&str, i32)], optional: &[&str]) -> Arc<Schema> {
        let fields: Vec<Field> = self
            .columns
            .iter()
            .filter(|c| c.optional.as_deref().is_none_or(|o| optional.contains(&o)))
            .map(|c| {
                let t = match (&c.data_type, sizes.iter().find(|(n, _)| *n == c.name)) {
                    (DataType::FixedSizeList(item, ANY_SIZE), Some(&(_, n))) => {
                        DataType::FixedSizeList(item.clone(), n)
                    }
                    (t, _) => t.clone(),
                };
                Field::new(&c.name, t, c.nullable)
            })
            .collect();
        let mut meta = std::collections::HashMap::new();
        meta.insert(META_DATASET.to_string(), self.dataset.clone());
        meta.insert(META_VERSION.to_string(), self.version.to_string());
        Arc::new(Schema::new_with_metadata(fields, meta))
    }

    pub fn column(&self, name: &str) -> Option<&ColumnSpec> {
        self.columns.iter().find(|c| c.name == name)
    }

    /// Checks a file's Arrow schema against this spec; `file` names the file in errors.
    pub fn check(&self, schema: &Schema, file: &str) -> Result<()> {
        for col in &self.columns {
            let Ok(field) = schema.field_with_name(&col.name) else {
                if let Some(setting) = &col.optional {
                    // Absent with its setting off; but a setting's columns come together.
                    if let Some(other) = self
                        .columns
                        .iter()
                        .find(|c| c.optional.as_ref() == Some(setting) && schema.field_with_name(&c.name).is_ok())
                    {
                        bail!(
                            "{file}: column '{}' is there but '{}' is missing (both are written when {setting} \
                             is on; dataset {} schema v{})",
                            other.name,
                            col.name,
                            self.dataset,
                            self.version
                        );
                    }
                    continue;
                }
                bail!("{file}: missing column '{}' (dataset {} schema v{})", col.name, self.dataset, self.version);
            };
            if !same_type(field.data_type(), &col.data_type) {
                bail!(
                    "{file}: column '{}' has type {}, but dataset {} schema v{} wants {}",
                    col.name,
                    type_name(field.data_type()),
                    self.dataset,
                    self.version,
                    type_name(&col.data_type)
                );
            }
            if field.is_nullable() != col.nullable {
                bail!(
                    "{file}: column '{}' is {}nullable, but dataset {} schema v{} says nullable = {}",
                    col.name,
                    if field.is_nullable() { "" } else { "not " },
                    self.dataset,
                    self.version,
                    col.nullable
                );
            }
        }
        for field in schema.fields() {
            if self.column(field.name()).is_none() {
                bail!(
                    "{file}: unexpected column '{}' (not in dataset {} schema v{})",
                    field.name(),
                    self.dataset,
                    self.version
                );
            }
        }
        if let Some(v) = schema.metadata().get(META_VERSION) {
            if v != &self.version.to_string() {
                bail!("{file}: written with {} schema v{v}, this build reads v{}", self.dataset, self.version);
            }
        }
        Ok(())
    }
}

/// The size of a `"size": "any"` fixed-size list in a spec.
pub const ANY_SIZE: i32 = -1;

pub const META_DATASET: &str = "unitedvln.dataset";
pub const META_VERSION: &str = "unitedvln.schema_version";

/// Types are equal including nullability of nested fields; nested field names are not
/// compared for lists ("item" vs "element" depends on the writer).
fn same_type(a: &DataType, b: &DataType) -> bool {
    match (a, b) {
        (DataType::List(x), DataType::List(y)) | (DataType::LargeList(x), DataType::LargeList(y)) => {
            x.is_nullable() == y.is_nullable() && same_type(x.data_type(), y.data_type())
        }
        (DataType::FixedSizeList(x, n), DataType::FixedSizeList(y, m)) => {
            (n == m || *m == ANY_SIZE || *n == ANY_SIZE)
                && x.is_nullable() == y.is_nullable()
                && same_type(x.data_type(), y.data_type())
        }
        (DataType::Struct(x), DataType::Struct(y)) => {
            x.len() == y.len()
                && x.iter().zip(y.iter()).all(|(f, g)| {
                    f.name() == g.name()
                        && f.is_nullable() == g.is_nullable()
                        && same_type(f.data_type(), g.data_type())
                })
        }
        _ => a == b,
    }
}

/// The schema-file spelling of an Arrow type.
pub fn type_name(t: &DataType) -> String {
    match t {
        DataType::Utf8 => "utf8".into(),
        DataType::UInt8 => "uint8".into(),
        DataType::UInt16 => "uint16".into(),
        DataType::UInt32 => "uint32".into(),
        DataType::UInt64 => "uint64".into(),
        DataType::Int32 => "int32".into(),
        DataType::Int64 => "int64".into(),
        DataType::Float32 => "float32".into(),
        DataType::Float64 => "float64".into(),
        DataType::Boolean => "bool".into(),
        DataType::List(f) => format!("list<{}>", type_name(f.data_type())),
        DataType::FixedSizeList(f, n) => {
            format!("fixed_size_list<{}, {n}>", type_name(f.data_type()))
        }
        DataType::Struct(fs) => format!(
            "struct<{}>",
            fs.iter().map(|f| format!("{}: {}", f.name(), type_name(f.data_type()))).collect::<Vec<_>>().join(", ")
        ),
        other => other.to_string(),
    }
}

fn parse_type(v: &Value, at: &str) -> Result<DataType> {
    match v {
        Value::String(s) => Ok(match s.as_str() {
            "utf8" => DataType::Utf8,
            "uint8" => DataType::UInt8,
            "uint16" => DataType::UInt16,
            "uint32" => DataType::UInt32,
            "uint64" => DataType::UInt64,
            "int32" => DataType::Int32,
            "int64" => DataType::Int64,
            "float32" => DataType::Float32,
            "float64" => DataType::Float64,
            "bool" => DataType::Boolean,
            other => bail!("{at}: unknown type '{other}'"),
        }),
        Value::Object(o) => {
            if let Some(item) = o.get("list") {
                Ok(DataType::List(Arc::new(Field::new("item", parse_type(item, at)?, false))))
            } else if let Some(item) = o.get("fixed_size_list") {
                // "any": the width is set by the configuration (feature sizes); it matches any size.
                let n = match o.get("size") {
                    Some(Value::String(s)) if s == "any" => ANY_SIZE as i64,
                    other => other
                        .and_then(Value::as_i64)
                        .ok_or_else(|| anyhow!("{at}: fixed_size_list needs 'size' (a number or \"any\")"))?,
                };
                Ok(DataType::FixedSizeList(Arc::new(Field::new("item", parse_type(item, at)?, false)), n as i32))
            } else if let Some(Value::Array(fields)) = o.get("struct") {
                let fs: Result<Vec<Field>> = fields
                    .iter()
                    .map(|f| parse_column(f, at).map(|c| Field::new(c.name, c.data_type, c.nullable)))
                    .collect();
                Ok(DataType::Struct(Fields::from(fs?)))
            } else {
                bail!("{at}: a type object needs 'list', 'fixed_size_list' or 'struct'")
            }
        }
        _ => bail!("{at}: a type is a string or an object"),
    }
}

fn parse_column(v: &Value, at: &str) -> Result<ColumnSpec> {
    let name = v.get("name").and_then(Value::as_str).ok_or_else(|| anyhow!("{at}: a column needs 'name'"))?;
    let at = format!("{at}: column '{name}'");
    let t = v.get("type").ok_or_else(|| anyhow!("{at}: needs 'type'"))?;
    Ok(ColumnSpec {
        name: name.to_string(),
        data_type: parse_type(t, &at)?,
        nullable: v.get("nullable").and_then(Value::as_bool).ok_or_else(|| anyhow!("{at}: needs 'nullable'"))?,
        description: v.get("description").and_then(Value::as_str).unwrap_or_default().to_string(),
        optional: match v.get("optional") {
            None => None,
            Some(Value::String(s)) => Some(s.clone()),
            Some(_) => bail!("{at}: 'optional' names the setting that writes the column (a string)"),
        },
    })
}

/// Parses a schema file's text; `origin` names it in errors.
pub fn parse_spec(text: &'static str, origin: &str) -> Result<DatasetSpec> {
    let v: Value = serde_json::from_str(text).with_context(|| format!("{origin}: not valid JSON"))?;
    let dataset = v.get("dataset").and_then(Value::as_str).ok_or_else(|| anyhow!("{origin}: needs 'dataset'"))?;
    let version = v.get("version").and_then(Value::as_u64).ok_or_else(|| anyhow!("{origin}: needs 'version'"))?;
    let cols = v.get("columns").and_then(Value::as_array).ok_or_else(|| anyhow!("{origin}: needs 'columns'"))?;
    Ok(DatasetSpec {
        dataset: dataset.to_string(),
        version: version as u32,
        description: v.get("description").and_then(Value::as_str).unwrap_or_default().to_string(),
        sort_key: v
            .get("sort_key")
            .and_then(Value::as_array)
            .map(|a| a.iter().filter_map(|s| s.as_str().map(String::from)).collect())
            .unwrap_or_default(),
        columns: cols.iter().map(|c| parse_column(c, origin)).collect::<Result<_>>()?,
        source: text,
    })
}

fn registry() -> &'static Vec<DatasetSpec> {
    static SPECS: OnceLock<Vec<DatasetSpec>> = OnceLock::new();
    SPECS.get_or_init(|| {
        SCHEMA_FILES
            .iter()
            .map(|(name, text)| {
                let spec = parse_spec(text, &format!("schemas/{name}.json")).expect("embedded schemas are valid");
                assert_eq!(spec.dataset, *name, "schemas/{name}.json names dataset {}", spec.dataset);
                spec
            })
            .collect()
    })
}

/// The spec of a dataset by name.
pub fn spec(name: &str) -> Result<&'static DatasetSpec> {
    registry().iter().find(|s| s.dataset == name).ok_or_else(|| {
        anyhow!(
            "no dataset named '{name}' (known: {})",
            registry().iter().map(|s| s.dataset.as_str()).collect::<Vec<_>>().join(", ")
        )
    })
}

/// All known dataset specs.
pub fn all() -> &'static [DatasetSpec] {
    registry()
}
