//! Building and reading the nested Arrow columns of the datasets. Nested field definitions
//! come from the dataset spec, so what is built always has the schema's exact type.

use std::sync::Arc;

use anyhow::{anyhow, bail, Result};
use arrow::array::{Array, ArrayRef, FixedSizeListArray, Float32Array, ListArray, StructArray};
use arrow::buffer::OffsetBuffer;
use arrow::datatypes::DataType;

use super::schema::{type_name, DatasetSpec};

fn column_type<'a>(spec: &'a DatasetSpec, name: &str) -> &'a DataType {
    &spec.column(name).unwrap_or_else(|| panic!("dataset {} has no column {name}", spec.dataset)).data_type
}

/// A FixedSizeList column from flat values (`values.len()` = rows · size).
pub fn fixed_size_list(dt: &DataType, values: ArrayRef) -> Result<ArrayRef> {
    let DataType::FixedSizeList(field, size) = dt else {
        bail!("internal: {} is not a fixed-size list", type_name(dt))
    };
    Ok(Arc::new(FixedSizeListArray::try_new(field.clone(), *size, values, None)?))
}

/// A List column from flat values and per-row lengths.
pub fn list(dt: &DataType, lengths: &[usize], values: ArrayRef) -> Result<ArrayRef> {
    let DataType::List(field) = dt else { bail!("internal: {} is not a list", type_name(dt)) };
    let offsets = OffsetBuffer::<i32>::from_lengths(lengths.iter().copied());
    Ok(Arc::new(ListArray::try_new(field.clone(), offsets, values, None)?))
}

/// The item type of a list or fixed-size list type.
pub fn item_type(dt: &DataType) -> &DataType {
    match dt {
        DataType::List(f) | DataType::FixedSizeList(f, _) => f.data_type(),
        other => other,
    }
}

/// A Struct column from its children in the spec's field order.
pub fn structs(dt: &DataType, children: Vec<ArrayRef>) -> Result<ArrayRef> {
    let DataType::Struct(fields) = dt else { bail!("internal: {} is not a struct", type_name(dt)) };
    Ok(Arc::new(StructArray::try_new(fields.clone(), children, None)?))
}

/// Column `name`'s type in `spec`.
pub fn spec_type<'a>(spec: &'a DatasetSpec, name: &str) -> &'a DataType {
    column_type(spec, name)
}

/// Float32 values of row `row` of a FixedSizeList<Float32> column.
pub fn fsl_row_f32(col: &FixedSizeListArray, row: usize) -> Result<Vec<f32>> {
    let v = col.value(row);
    let f =
        v.as_any().downcast_ref::<Float32Array>().ok_or_else(|| anyhow!("fixed-size list items are not float32"))?;
    Ok(f.values().to_vec())
}
