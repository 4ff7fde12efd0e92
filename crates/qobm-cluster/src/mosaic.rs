//! `mosaic.toml` (DESIGN.md "Rig, plan and mosaic"): the fields of a mosaic acquisition,
//! each an acquisition folder, with the stage position of each.

use std::path::{Path, PathBuf};

use toml::{Table, Value};

use crate::{ClusterError, Result};

/// One field of a mosaic as `mosaic.toml` lists it.
#[derive(Debug, Clone, PartialEq)]
pub struct MosaicField {
    /// The field's name (unique in the mosaic).
    pub name: String,
    /// Its acquisition folder (absolute).
    pub dir: PathBuf,
    /// Stage x position (µm).
    pub x_um: f64,
    /// Stage y position (µm).
    pub y_um: f64,
}

/// A mosaic acquisition.
#[derive(Debug, Clone, PartialEq)]
pub struct Mosaic {
    /// The mosaic folder (absolute).
    pub dir: PathBuf,
    /// Field size `[x, y]` in µm, as written.
    pub field_size_um: [f64; 2],
    /// The fields, in file order.
    pub fields: Vec<MosaicField>,
}

fn bad(path: &Path, reason: impl Into<String>) -> ClusterError {
    ClusterError::Invalid {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// A name usable as one path component of the store: not empty, no `/`, not `.`/`..`,
/// not starting with `.` (temporary names).
pub(crate) fn check_name(name: &str) -> std::result::Result<(), String> {
    if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
        return Err(format!(
            "field name {name:?} must be a plain folder name (not empty, no '/', not starting with '.')"
        ));
    }
    Ok(())
}

impl Mosaic {
    /// Reads `DIR/mosaic.toml`; errors name the file and the field (by index and name).
    pub fn read(dir: &Path) -> Result<Mosaic> {
        let dir = std::path::absolute(dir).map_err(|source| ClusterError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let path = dir.join("mosaic.toml");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            bad(
                &path,
                format!(
                    "cannot read the mosaic manifest ({e}); is {} a mosaic acquisition folder?",
                    dir.display()
                ),
            )
        })?;
        let t: Table = text
            .parse()
            .map_err(|e| bad(&path, format!("not TOML: {e}")))?;
        match t.get("format").and_then(Value::as_str) {
            Some("qobm-mosaic/1") => {}
            other => {
                return Err(bad(
                    &path,
                    format!("format is {other:?}, expected \"qobm-mosaic/1\""),
                ))
            }
        }
        if t.get("complete").and_then(Value::as_bool) == Some(false) {
            let why = t
                .get("reason")
                .and_then(Value::as_str)
                .unwrap_or("no reason");
            return Err(bad(
                &path,
                format!("the mosaic is incomplete (complete = false: {why})"),
            ));
        }
        let num = |v: &Value| v.as_float().or_else(|| v.as_integer().map(|i| i as f64));
        let size = match t.get("field_size_um").and_then(Value::as_array) {
            Some(a) if a.len() == 2 => match (num(&a[0]), num(&a[1])) {
                (Some(x), Some(y)) => [x, y],
                _ => return Err(bad(&path, "field_size_um must be two numbers [x, y] µm")),
            },
            _ => return Err(bad(&path, "field_size_um must be two numbers [x, y] µm")),
        };
        let list = t
            .get("fields")
            .and_then(Value::as_array)
            .filter(|a| !a.is_empty())
            .ok_or_else(|| bad(&path, "no [[fields]]"))?;
        let mut fields = Vec::with_capacity(list.len());
        for (i, f) in list.iter().enumerate() {
            let name = f.get("name").and_then(Value::as_str).unwrap_or("");
            let at = format!("field {i} ({name:?})");
            let s = |k: &str| {
                f.get(k)
                    .and_then(Value::as_str)
                    .ok_or_else(|| bad(&path, format!("{at}: `{k}` must be a string")))
            };
            let n = |k: &str| {
                f.get(k)
                    .and_then(num)
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| bad(&path, format!("{at}: `{k}` must be a number (µm)")))
            };
            let name = s("name")?.to_string();
            check_name(&name).map_err(|r| bad(&path, format!("{at}: {r}")))?;
            if fields.iter().any(|g: &MosaicField| g.name == name) {
                return Err(bad(&path, format!("{at}: the name is used twice")));
            }
            if f.get("complete").and_then(Value::as_bool) == Some(false) {
                return Err(bad(&path, format!("{at}: complete = false")));
            }
            fields.push(MosaicField {
                dir: dir.join(s("dir")?),
                x_um: n("x_um")?,
                y_um: n("y_um")?,
                name,
            });
        }
        Ok(Mosaic {
            dir,
            field_size_um: size,
            fields,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_the_file_and_the_field() {
        let d = tempfile::tempdir().unwrap();
        let err = Mosaic::read(d.path()).unwrap_err().to_string();
        assert!(err.contains("mosaic.toml"), "{err}");
        let text = "format = \"qobm-mosaic/1\"\nfield_size_um = [10.0, 10.0]\n\
                    [[fields]]\nname = \"a\"\ndir = \"a\"\nx_um = 0.0\ny_um = 0.0\n\
                    [[fields]]\nname = \"b\"\ndir = \"b\"\nx_um = \"far\"\ny_um = 0.0\n";
        std::fs::write(d.path().join("mosaic.toml"), text).unwrap();
        let err = Mosaic::read(d.path()).unwrap_err().to_string();
        assert!(
            err.contains("field 1 (\"b\")") && err.contains("x_um"),
            "{err}"
        );
        std::fs::write(d.path().join("mosaic.toml"), text.replace("\"far\"", "5")).unwrap();
        let m = Mosaic::read(d.path()).unwrap();
        assert_eq!(m.fields[1].x_um, 5.0);
        assert_eq!(m.fields[1].dir, d.path().join("b"));
    }
}
