//! Thin layer over the `parquet` crate's record API: open a file, read only the named columns,
//! and only the row groups that can hold a given episode (pruned by the `episode_index` column
//! statistics that lerobot's writers always produce).

use std::fs::File;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::data_type::DataType;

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

    /// The path and physical type of the single leaf under top-level column `name` with at
    /// most one list level (`["x"]` or `["x", "list", "element"]`), if there is exactly one.
    pub(crate) fn numeric_leaf(
        &self,
        name: &str,
    ) -> Option<(Vec<String>, parquet::basic::Type, bool)> {
        let descr = self.reader.metadata().file_metadata().schema_descr();
        let mut found = None;
        for i in 0..descr.num_columns() {
            let c = descr.column(i);
            if c.path().parts()[0] == name {
                use parquet::basic::ConvertedType as C;
                let unsigned = matches!(
                    c.converted_type(),
                    C::UINT_8 | C::UINT_16 | C::UINT_32 | C::UINT_64
                );
                if found.is_some() || unsigned {
                    return None;
                }
                found = Some((
                    c.path().parts().to_vec(),
                    c.physical_type(),
                    c.max_rep_level() == 1,
                ));
            }
        }
        found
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

    /// Number of rows in the file.
    pub(crate) fn num_rows(&self) -> usize {
        self.reader.metadata().file_metadata().num_rows().max(0) as usize
    }

    /// The values of one leaf column (`path`, e.g. `["timestamp"]`,
    /// `["observation.images.top", "bytes"]` or `["action", "list", "element"]`) for the file
    /// rows `rows`, with their definition levels (and repetition levels for a list leaf) and the
    /// leaf's maximum definition level: a level entry holds a value iff its definition level
    /// equals it; the values vector holds only those. Pages before the range are skipped without
    /// being decompressed, so an episode's cells cost the same in a packed file as in its own
    /// file. `Ok(None)` when there is no such leaf or it is repeated or of another type.
    pub(crate) fn leaf_range<T: DataType>(
        &self,
        path: &[&str],
        rows: Range<usize>,
        episode: Option<usize>,
    ) -> Result<Option<Leaf<T::T>>, DataError> {
        let md = self.reader.metadata();
        let descr = md.file_metadata().schema_descr();
        let Some(leaf) = (0..descr.num_columns()).find(|&i| {
            let c = descr.column(i);
            let parts = c.path().parts();
            parts.len() == path.len() && parts.iter().zip(path).all(|(a, b)| a == b)
        }) else {
            return Ok(None);
        };
        let col = descr.column(leaf);
        if col.max_rep_level() > 1 || col.physical_type() != T::get_physical_type() {
            return Ok(None);
        }
        let repeated = col.max_rep_level() == 1;
        let err = |e| DataError::parquet(&self.path, episode, e);
        let mut out = Leaf {
            def_levels: Vec::with_capacity(rows.len()),
            rep_levels: Vec::new(),
            values: Vec::with_capacity(rows.len()),
            max_def: col.max_def_level(),
        };
        let mut group_start = 0usize;
        for g in 0..md.num_row_groups() {
            let n = md.row_group(g).num_rows().max(0) as usize;
            let group = group_start..group_start + n;
            group_start += n;
            let (lo, hi) = (rows.start.max(group.start), rows.end.min(group.end));
            if lo >= hi {
                continue;
            }
            let reader = self.reader.get_row_group(g).map_err(err)?;
            let Some(mut col) = T::get_column_reader(reader.get_column_reader(leaf).map_err(err)?)
            else {
                return Ok(None);
            };
            let skip = lo - group.start;
            if col.skip_records(skip).map_err(err)? != skip {
                return Err(err(parquet::errors::ParquetError::EOF(format!(
                    "row group {g} ends before row {lo}"
                ))));
            }
            let mut left = hi - lo;
            while left > 0 {
                let (records, _, _) = col
                    .read_records(
                        left,
                        Some(&mut out.def_levels),
                        repeated.then_some(&mut out.rep_levels),
                        &mut out.values,
                    )
                    .map_err(err)?;
                if records == 0 {
                    return Err(err(parquet::errors::ParquetError::EOF(format!(
                        "row group {g} ends before row {hi}"
                    ))));
                }
                left -= records;
            }
        }
        let got = if repeated {
            out.rep_levels.iter().filter(|&&r| r == 0).count()
        } else {
            out.def_levels.len()
        };
        if got != rows.len() {
            return Err(DataError::invalid(
                &self.path,
                format!(
                    "rows {}..{} requested but the file has {} rows",
                    rows.start,
                    rows.end,
                    self.num_rows()
                ),
            ));
        }
        Ok(Some(out))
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

/// One leaf column over a row range (see [`Table::leaf_range`]).
pub(crate) struct Leaf<V> {
    /// Definition level per row (per list slot for a list leaf).
    pub def_levels: Vec<i16>,
    /// Repetition levels (list leaves only; 0 starts a row).
    pub rep_levels: Vec<i16>,
    /// Values of the rows whose level is `max_def`, in row order.
    pub values: Vec<V>,
    /// The leaf's maximum definition level.
    pub max_def: i16,
}

impl<V: Clone> Leaf<V> {
    /// For a list leaf of non-null elements: the values, and each row's element count.
    /// `None` when an element is null (the caller falls back to the record reader).
    pub(crate) fn list_counts(&self) -> Option<Vec<usize>> {
        let mut counts: Vec<usize> = Vec::new();
        for (&d, &r) in self.def_levels.iter().zip(&self.rep_levels) {
            if r == 0 {
                counts.push(0);
            }
            let last = counts.last_mut()?;
            if d == self.max_def {
                *last += 1;
            } else if d == self.max_def - 1 {
                return None; // null element
            }
        }
        Some(counts)
    }

    /// One `Option` per row.
    pub(crate) fn into_options(self) -> Vec<Option<V>> {
        let mut values = self.values.into_iter();
        self.def_levels
            .iter()
            .map(|&d| {
                if d == self.max_def {
                    values.next()
                } else {
                    None
                }
            })
            .collect()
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

#[cfg(test)]
mod tests {
    // (`List` cannot be built outside the parquet crate; list columns are covered by
    // tests/data_reader.rs on the real fixture files.)
    use super::*;

    #[test]
    fn scalars_widen_and_reject_non_numbers() {
        let mut out = Vec::new();
        for f in [
            Field::Float(1.5),
            Field::Double(2.0),
            Field::Long(-3),
            Field::Bool(true),
            Field::Int(7),
        ] {
            assert!(push_numbers(&f, &mut out));
        }
        assert_eq!(out, [1.5, 2.0, -3.0, 1.0, 7.0]);
        assert!(!push_numbers(&Field::Str("x".into()), &mut out));
        assert!(!push_numbers(&Field::Null, &mut out));
        assert_eq!(field_strings(&Field::Str("a".into())), None);
        assert_eq!(field_i64(&Field::UInt(5)), Some(5));
        assert_eq!(field_i64(&Field::ULong(u64::MAX)), None);
        assert_eq!(field_f64(&Field::Float(0.25)), Some(0.25));
    }
}
