//! Reading a scene: RON parsing with file:line:column errors, `--set key.path=value`
//! overrides, and value validation that names each bad field.

use std::path::{Path, PathBuf};

use ron::extensions::Extensions;
use serde_json::Value as Json;

use super::Scene;
use crate::error::SceneError;
use crate::registry::{closest, with_registry, Registry};

/// A parsed, overridden and validated scene.
pub struct LoadedScene {
    /// The scene.
    pub scene: Scene,
    /// The file it came from, as shown in messages (`<built-in default>` for the embedded one).
    pub file: String,
    /// Directory for relative input paths.
    pub dir: PathBuf,
}

impl LoadedScene {
    /// The resolved scene as RON (every default filled in); the run directory stores it.
    pub fn resolved_ron(&self) -> String {
        resolved_ron(&self.scene)
    }
}

/// Canonical RON text of a scene.
pub fn resolved_ron(scene: &Scene) -> String {
    let cfg = ron::ser::PrettyConfig::new()
        .struct_names(false)
        .indentor("  ".to_string());
    ron::ser::to_string_pretty(scene, cfg).expect("a scene always serialises")
}

fn ron_options() -> ron::Options {
    ron::Options::default().with_default_extension(Extensions::IMPLICIT_SOME)
}

/// Parses scene text; `file` is used in messages. Does not validate values.
pub fn parse_scene(text: &str, file: &str, registry: &Registry) -> Result<Scene, SceneError> {
    // A UTF-8 byte order mark (as some Windows editors write) is not part of the text.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    if text.trim().is_empty() {
        return Err(SceneError::Parse {
            file: file.into(),
            line: 1,
            col: 1,
            message: "the scene is empty; a scene is a RON struct `( effects: [...], stages: [...], ... )`".into(),
        });
    }
    with_registry(registry, || ron_options().from_str::<Scene>(text)).map_err(|e| {
        SceneError::Parse {
            file: file.into(),
            line: e.span.start.line,
            col: e.span.start.col,
            message: e.code.to_string(),
        }
    })
}

/// Reads, parses, applies overrides (`key.path=value`, value in RON) and validates a scene.
/// Nothing is written anywhere.
pub fn load_scene(
    path: &Path,
    overrides: &[String],
    registry: &Registry,
) -> Result<LoadedScene, SceneError> {
    let bytes = std::fs::read(path).map_err(|source| SceneError::Read {
        path: path.into(),
        source,
    })?;
    let file = path.display().to_string();
    let text = String::from_utf8(bytes).map_err(|e| SceneError::Parse {
        file: file.clone(),
        line: 1,
        col: 1,
        message: format!(
            "not UTF-8 text (invalid byte at offset {}); a scene is a RON text file",
            e.utf8_error().valid_up_to()
        ),
    })?;
    let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
    load_text(&text, &file, dir, overrides, registry)
}

/// As [`load_scene`], from text already in memory.
pub fn load_text(
    text: &str,
    file: &str,
    dir: PathBuf,
    overrides: &[String],
    registry: &Registry,
) -> Result<LoadedScene, SceneError> {
    let mut scene = parse_scene(text, file, registry)?;
    if !overrides.is_empty() {
        let mut json = serde_json::to_value(&scene).map_err(|e| SceneError::Value {
            file: file.into(),
            field: "<scene>".into(),
            message: format!("cannot apply --set: {e}"),
        })?;
        for o in overrides {
            apply_override(&mut json, o).map_err(|message| SceneError::Value {
                file: file.into(),
                field: format!("--set {o}"),
                message,
            })?;
        }
        scene = with_registry(registry, || {
            serde_path_to_error::deserialize::<_, Scene>(json)
        })
        .map_err(|e| SceneError::Value {
            file: file.into(),
            field: e.path().to_string(),
            message: format!("{} (after --set)", e.inner()),
        })?;
    }
    validate(&scene, file)?;
    Ok(LoadedScene {
        scene,
        file: file.into(),
        dir,
    })
}

fn validate(scene: &Scene, file: &str) -> Result<(), SceneError> {
    let mut errors: Vec<SceneError> = scene
        .check_values()
        .into_iter()
        .map(|(field, message)| SceneError::Value {
            file: file.into(),
            field,
            message,
        })
        .collect();
    for (i, st) in scene.stages.0.iter().enumerate() {
        let name = st.typetag_name();
        if let Some(first) = scene.stages.0[..i]
            .iter()
            .position(|o| o.typetag_name() == name)
        {
            errors.push(SceneError::Value {
                file: file.into(),
                field: format!("stages[{i}] ({name})"),
                message: format!(
                    "'{name}' is already stages[{first}]; a stage type may be listed once (a second copy would apply its effect again, e.g. heat the ice twice): merge their parameters into one entry"
                ),
            });
            continue;
        }
        let checked = st.validate_caught().unwrap_or_else(|e| {
            Err(vec![crate::ParamError {
                field: "(validate)".into(),
                message: e.to_string(),
            }])
        });
        if let Err(es) = checked {
            for e in es {
                errors.push(SceneError::Value {
                    file: file.into(),
                    field: format!("stages[{i}] ({}).{}", st.typetag_name(), e.field),
                    message: e.message,
                });
            }
        }
    }
    match errors.len() {
        0 => Ok(()),
        1 => Err(errors.pop().expect("one")),
        _ => Err(SceneError::Many(errors)),
    }
}

/// Applies one `key.path=value` override to the JSON form of a scene. Array elements are
/// addressed by index; in `stages`, also by stage name (`stages.AirHeat.coefficient`), and a
/// stage's parameters need no `params.` prefix.
pub fn apply_override(root: &mut Json, spec: &str) -> Result<(), String> {
    let (path, raw) = spec
        .split_once('=')
        .ok_or_else(|| format!("expected key.path=value, got '{spec}'"))?;
    let not_finite = raw
        .split(|c: char| !(c.is_ascii_alphanumeric() || c == '.' || c == '_'))
        .find(|t| {
            t.parse::<f64>().is_ok_and(|x| !x.is_finite())
                || ["nan", "inf", "infinity"].contains(&t.to_ascii_lowercase().as_str())
        });
    if let Some(t) = not_finite {
        return Err(format!(
            "every value must be a finite number; got {t} in '{}'",
            raw.trim()
        ));
    }
    let value = override_value(raw.trim())?;
    let segs: Vec<&str> = path.trim().split('.').collect();
    if segs.iter().any(|s| s.is_empty()) {
        return Err(format!("empty segment in key path '{path}'"));
    }
    let mut cur = root;
    let mut walked = String::new();
    for (n, seg) in segs.iter().enumerate() {
        let last = n + 1 == segs.len();
        // A stage entry: its parameters are addressed directly.
        let is_stage =
            matches!(&*cur, Json::Object(m) if m.contains_key("type") && m.contains_key("params"));
        if is_stage && *seg != "type" && *seg != "params" {
            cur = cur.get_mut("params").expect("checked");
        }
        cur = match cur {
            Json::Object(m) => {
                if !m.contains_key(*seg) {
                    let near = closest(seg, m.keys().map(String::as_str));
                    return Err(format!(
                        "no key '{seg}' under '{}'{}; keys there: {}",
                        if walked.is_empty() {
                            "<scene>"
                        } else {
                            &walked
                        },
                        if near.is_empty() {
                            String::new()
                        } else {
                            format!(" (did you mean '{}'?)", near[0])
                        },
                        m.keys().cloned().collect::<Vec<_>>().join(", ")
                    ));
                }
                m.get_mut(*seg).expect("checked")
            }
            Json::Array(a) => {
                let idx = match seg.parse::<usize>() {
                    Ok(i) => i,
                    Err(_) => {
                        let hits: Vec<usize> = a
                            .iter()
                            .enumerate()
                            .filter(|(_, e)| e.get("type").and_then(Json::as_str) == Some(seg))
                            .map(|(i, _)| i)
                            .collect();
                        match hits.as_slice() {
                            [i] => *i,
                            [] => {
                                return Err(format!(
                                    "no element '{seg}' in '{walked}' (use an index 0..{})",
                                    a.len()
                                ))
                            }
                            _ => {
                                return Err(format!(
                                    "'{seg}' names several stages in '{walked}'; use an index"
                                ))
                            }
                        }
                    }
                };
                let len = a.len();
                a.get_mut(idx).ok_or_else(|| {
                    format!("index {idx} out of range in '{walked}' ({len} elements)")
                })?
            }
            _ => return Err(format!("'{walked}' is a value, not a struct or list")),
        };
        if !walked.is_empty() {
            walked.push('.');
        }
        walked.push_str(seg);
        if last {
            *cur = value;
            return Ok(());
        }
    }
    Ok(())
}

/// The JSON form of an override value written in RON. An enum variant with data,
/// `Name(...)`, becomes `{"Name": ...}` (a one-element tuple is a newtype variant); a bare
/// word is a unit variant or a string.
fn override_value(raw: &str) -> Result<Json, String> {
    let ident_len = raw
        .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
        .unwrap_or(raw.len());
    let (name, rest) = raw.split_at(ident_len);
    if ident_len == raw.len()
        && name.starts_with(|c: char| c.is_ascii_uppercase())
        && name != "None"
    {
        return Ok(Json::String(name.to_string())); // a unit variant
    }
    if ident_len > 0
        && name.starts_with(|c: char| c.is_ascii_uppercase())
        && rest.trim_start().starts_with('(')
    {
        if let Ok(inner) = ron_options().from_str::<Json>(rest.trim()) {
            let inner = match inner {
                Json::Array(mut a) if a.len() == 1 => a.pop().expect("one"),
                other => other,
            };
            // `Name(())`: a variant whose struct takes its defaults.
            let inner = match inner {
                Json::Null => Json::Object(serde_json::Map::new()),
                other => other,
            };
            let mut m = serde_json::Map::new();
            m.insert(name.to_string(), inner);
            return Ok(Json::Object(m));
        }
    }
    match ron_options().from_str::<Json>(raw) {
        Ok(v) => Ok(v),
        // A bare word is a string; anything with RON's punctuation must parse.
        Err(e) if raw.contains(['(', ')', '[', ']', '{', '}', '"', ',', ':']) => Err(format!(
            "the value '{raw}' is not valid RON: {} at column {}",
            e.code, e.span.start.col
        )),
        Err(_) => Ok(Json::String(raw.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::override_value;
    use serde_json::json;

    #[test]
    fn an_override_names_a_variant_with_its_data_or_its_defaults() {
        assert_eq!(
            override_value("Size(0.002)").unwrap(),
            json!({"Size": 0.002})
        );
        assert_eq!(
            override_value("DivergenceFree((density_tolerance: 0.01))").unwrap(),
            json!({"DivergenceFree": {"density_tolerance": 0.01}})
        );
        assert_eq!(
            override_value("DivergenceFree(())").unwrap(),
            json!({"DivergenceFree": {}})
        );
        assert_eq!(
            override_value("WeaklyCompressible").unwrap(),
            json!("WeaklyCompressible")
        );
    }
}
