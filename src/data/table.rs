//! Thin layer over the `parquet` crate's record API: open a file, read only the named columns,
//! and only the row groups that can hold a given episode (pruned by the `episode_index` column
//! statistics that lerobot's writers always produce).

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::statistics::Statistics;
use parquet::record::{Field, Row};
use parquet::schema::types::Type;

use super::error::DataError;

/// One open parquet file.
pub(crate) struct Table {
    path: PathBuf,
    reader: SerializedFileReader<File>,
}

impl Table {
    /// Opens `path` and parses its footer.
    pub(crate) fn open(path: &Path, episode: Option<usize>) -> Result<Self, DataError> {
        let file = File::open(path).map_err(|e| DataError::io(path, e))?;
        let reader =
            SerializedFileReader::new(file).map_err(|e| DataError::parquet(path, episode, e))?;
        Ok(Table {
            path: path.to_path_buf(),
            reader,
        })
    }

    /// Top-level column names, schema order.
    pub(crate) fn column_names(&self) -> Vec<String> {
        self.root_fields()
            .iter()
            .map(|f| f.name().to_string())
            .collect()
    }

    fn root_fields(&self) -> &[Arc<Type>] {
        self.reader
            .metadata()
            .file_metadata()
            .schema_descr()
            .root_schema()
            .get_fields()
    }

    /// A projection schema holding only the top-level columns `names` (any order).
    fn projection(&self, names: &[&str]) -> Result<Type, DataError> {
        let fields = self.root_fields();
        let mut picked = Vec::with_capacity(names.len());
        for name in names {
            match fields.iter().find(|f| f.name() == *name) {
                Some(f) => picked.push(f.clone()),
                None => {
                    return Err(DataError::invalid(
                        &self.path,
                        format!(
                            "parquet file has no column {name:?} (columns: {}); the file does not \
                             match meta/info.json, re-export the dataset",
                            self.column_names().join(", ")
                        ),
                    ))
                }
            }
        }
        // Keep schema order so the projection is a valid sub-schema.
        picked.sort_by_key(|p| fields.iter().position(|f| f.name() == p.name()));
        Type::group_type_builder("schema")
            .with_fields(picked)
            .build()
            .map_err(|e| DataError::parquet(&self.path, None, e))
    }

    /// All rows of the columns `names`, file order; each row's fields in `names` order.
    pub(crate) fn rows(
        &self,
        names: &[&str],
        episode: Option<usize>,
    ) -> Result<Vec<Vec<Field>>, DataError> {
        let n = self.reader.metadata().num_row_groups();
        self.read_row_groups(names, (0..n).collect(), episode, |_| true)
    }

    /// The rows of `episode` (rows whose `episode_index` equals it), file order; each row's
    /// fields in `names` order. Row groups whose statistics exclude the episode are skipped.
    pub(crate) fn episode_rows(
        &self,
        names: &[&str],
        episode: usize,
    ) -> Result<Vec<Vec<Field>>, DataError> {
        let md = self.reader.metadata();
        let ep = episode as i64;
        let groups: Vec<usize> = (0..md.num_row_groups())
            .filter(|&i| {
                let rg = md.row_group(i);
                let stats = rg
                    .columns()
                    .iter()
                    .find(|c| c.column_path().string() == "episode_index")
                    .and_then(|c| c.statistics());
                match stats {
                    Some(Statistics::Int64(s)) => match (s.min_opt(), s.max_opt()) {
                        (Some(&lo), Some(&hi)) => lo <= ep && ep <= hi,
                        _ => true,
                    },
                    _ => true,
                }
            })
            .collect();
        let mut with_ep: Vec<&str> = names.to_vec();
        with_ep.push("episode_index");
        let last = with_ep.len() - 1;
        let rows = self.read_row_groups(
            &with_ep,
            groups,
            Some(episode),
            |row| matches!(field_i64(&row[last]), Some(v) if v == ep),
        )?;
        Ok(rows
            .into_iter()
            .map(|mut r| {
                r.truncate(last);
                r
            })
            .collect())
    }

    fn read_row_groups(
        &self,
        names: &[&str],
        groups: Vec<usize>,
        episode: Option<usize>,
        keep: impl Fn(&[Field]) -> bool,
    ) -> Result<Vec<Vec<Field>>, DataError> {
        let proj = self.projection(names)?;
        let mut out = Vec::new();
        for g in groups {
            let rg = self
                .reader
                .get_row_group(g)
                .map_err(|e| DataError::parquet(&self.path, episode, e))?;
            let iter = rg
                .get_row_iter(Some(proj.clone()))
                .map_err(|e| DataError::parquet(&self.path, episode, e))?;
            for row in iter {
                let row = row.map_err(|e| DataError::parquet(&self.path, episode, e))?;
                let fields = reorder(row, names);
                if keep(&fields) {
                    out.push(fields);
                }
            }
        }
        Ok(out)
    }
}

/// The fields of `row` in `names` order (missing names become `Field::Null`).
fn reorder(row: Row, names: &[&str]) -> Vec<Field> {
    let mut cols = row.into_columns();
    names
        .iter()
        .map(|n| match cols.iter().position(|(c, _)| c == n) {
            Some(i) => cols.swap_remove(i).1,
            None => Field::Null,
        })
        .collect()
}

/// An integer field as i64.
pub(crate) fn field_i64(f: &Field) -> Option<i64> {
    Some(match f {
        Field::Byte(v) => *v as i64,
        Field::Short(v) => *v as i64,
        Field::Int(v) => *v as i64,
        Field::Long(v) => *v,
        Field::UByte(v) => *v as i64,
        Field::UShort(v) => *v as i64,
        Field::UInt(v) => *v as i64,
        Field::ULong(v) => i64::try_from(*v).ok()?,
        _ => return None,
    })
}

/// A numeric (or boolean) scalar field as f64.
pub(crate) fn field_f64(f: &Field) -> Option<f64> {
    Some(match f {
        Field::Bool(v) => *v as u8 as f64,
        Field::Float16(v) => v.to_f64(),
        Field::Float(v) => *v as f64,
        Field::Double(v) => *v,
        other => field_i64(other)? as f64,
    })
}

/// Appends the numbers of a scalar or (nested) list field to `out`, as f32; `false` when the
/// field holds something that is not a number.
pub(crate) fn push_numbers(f: &Field, out: &mut Vec<f32>) -> bool {
    match f {
        Field::ListInternal(list) => list.elements().iter().all(|e| push_numbers(e, out)),
        Field::Float(v) => {
            out.push(*v);
            true
        }
        other => match field_f64(other) {
            Some(v) => {
                out.push(v as f32);
                true
            }
            None => false,
        },
    }
}

/// A list-of-strings field.
pub(crate) fn field_strings(f: &Field) -> Option<Vec<String>> {
    match f {
        Field::ListInternal(list) => list
            .elements()
            .iter()
            .map(|e| match e {
                Field::Str(s) => Some(s.clone()),
                _ => None,
            })
            .collect(),
        _ => None,
    }
}
