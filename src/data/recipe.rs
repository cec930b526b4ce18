//! Expression label recipes: ARKit blendshape weights at apex per label, read
//! from a TOML data file (`assets/labels.toml` is embedded as the default).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The default recipes, compiled into the binary.
pub const EMBEDDED_LABELS: &str = include_str!("../../assets/labels.toml");

/// How the embedded recipes are named in messages and manifests.
pub const EMBEDDED_LABELS_NAME: &str = "<embedded assets/labels.toml>";

/// Largest allowed |lag| (fraction of the onset/offset duration).
pub const MAX_LAG: f32 = 0.2;

/// Corrective shapes: (corrective, driver). The corrective may only appear with
/// its driver, never above it, and follows the driver's timing.
pub const CORRECTIVES: &[(&str, &str)] = &[("mouthClose", "jawOpen")];

/// Recipe-file failures; each names the file, and the label and shape where known.
#[derive(Debug, thiserror::Error)]
pub enum RecipeError {
    #[error("label recipes {file}: cannot read: {error}")]
    Io { file: String, error: std::io::Error },
    #[error("label recipes {file}: malformed: {message}")]
    Malformed { file: String, message: String },
    #[error("label recipes {file}, label `{label}`: unknown shape `{shape}`")]
    UnknownShape {
        file: String,
        label: String,
        shape: String,
    },
    #[error("label recipes {file}, label `{label}`: {message}")]
    Invalid {
        file: String,
        label: String,
        message: String,
    },
}

/// One shape of a recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShapeWeight {
    /// Index into the face model's expression shapes.
    pub shape: usize,
    /// The shape's ARKit name.
    pub name: String,
    /// Apex weight in (0, 1].
    pub weight: f32,
    /// Onset/offset lag as a fraction of the phase duration.
    pub lag: f32,
}

/// One label: its apex weights (sorted by shape index) and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LabelRecipe {
    pub name: String,
    pub why: String,
    pub weights: Vec<ShapeWeight>,
}

impl LabelRecipe {
    /// The apex weight of shape `shape` (0 when the recipe does not use it).
    pub fn weight_of(&self, shape: usize) -> f32 {
        self.weights
            .iter()
            .find(|w| w.shape == shape)
            .map_or(0.0, |w| w.weight)
    }

    /// The blend `(1 - w) * self + w * other`: every shape of either recipe with the weighted
    /// apex weight, and the lag of the recipe that gives it more weight (the mean of both lags,
    /// weighted the same way, when both use it). Sorted by shape index.
    pub fn blend(&self, other: &LabelRecipe, w: f32) -> LabelRecipe {
        let mut shapes: Vec<usize> = self
            .weights
            .iter()
            .chain(&other.weights)
            .map(|s| s.shape)
            .collect();
        shapes.sort_unstable();
        shapes.dedup();
        let find =
            |r: &LabelRecipe, shape: usize| r.weights.iter().find(|s| s.shape == shape).cloned();
        let weights = shapes
            .into_iter()
            .filter_map(|shape| {
                let (a, b) = (find(self, shape), find(other, shape));
                let (wa, wb) = (
                    a.as_ref().map_or(0.0, |s| s.weight) * (1.0 - w),
                    b.as_ref().map_or(0.0, |s| s.weight) * w,
                );
                let name = a.as_ref().or(b.as_ref())?.name.clone();
                let lag = match (&a, &b) {
                    (Some(a), Some(b)) => {
                        (wa * a.lag + wb * b.lag) / (wa + wb).max(f32::MIN_POSITIVE)
                    }
                    (Some(a), None) => a.lag,
                    (None, Some(b)) => b.lag,
                    (None, None) => 0.0,
                };
                Some(ShapeWeight {
                    shape,
                    name,
                    weight: wa + wb,
                    lag: lag.clamp(-MAX_LAG, MAX_LAG),
                })
            })
            .filter(|s| s.weight > 0.0)
            .collect();
        LabelRecipe {
            name: format!("{}+{}", self.name, other.name),
            why: format!("{:.2} {} + {:.2} {}", 1.0 - w, self.name, w, other.name),
            weights,
        }
    }
}

/// All labels of a recipe file, in file order (= label index order).
#[derive(Debug, Clone, PartialEq)]
pub struct RecipeBook {
    /// The file's path, or [`EMBEDDED_LABELS_NAME`].
    pub file: String,
    /// sha256 of the file's text.
    pub sha256: String,
    pub labels: Vec<LabelRecipe>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    label: Vec<RawLabel>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLabel {
    name: String,
    why: String,
    weights: BTreeMap<String, f64>,
    #[serde(default)]
    lag: BTreeMap<String, f64>,
}

impl RecipeBook {
    /// The embedded default recipes.
    pub fn embedded(shape_names: &[String]) -> Result<Self, RecipeError> {
        Self::parse(EMBEDDED_LABELS, EMBEDDED_LABELS_NAME, shape_names)
    }

    /// Read recipes from a TOML file.
    pub fn load(path: &Path, shape_names: &[String]) -> Result<Self, RecipeError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|error| RecipeError::Io {
            file: file.clone(),
            error,
        })?;
        Self::parse(&text, &file, shape_names)
    }

    /// `path` if given, else the embedded recipes.
    pub fn load_or_embedded(
        path: Option<&Path>,
        shape_names: &[String],
    ) -> Result<Self, RecipeError> {
        match path {
            Some(p) => Self::load(p, shape_names),
            None => Self::embedded(shape_names),
        }
    }

    /// Parse recipe TOML; `file` names the source in errors.
    pub fn parse(text: &str, file: &str, shape_names: &[String]) -> Result<Self, RecipeError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| RecipeError::Malformed {
            file: file.to_string(),
            message: e.to_string().trim().replace('\n', " "),
        })?;
        if raw.label.is_empty() {
            return Err(RecipeError::Malformed {
                file: file.to_string(),
                message: "no [[label]] entries".to_string(),
            });
        }
        let mut labels: Vec<LabelRecipe> = Vec::with_capacity(raw.label.len());
        for r in raw.label {
            let recipe = resolve_label(r, file, shape_names)?;
            if labels.iter().any(|l| l.name == recipe.name) {
                return Err(invalid(
                    file,
                    &recipe.name,
                    "label defined twice".to_string(),
                ));
            }
            labels.push(recipe);
        }
        Ok(Self {
            file: file.to_string(),
            sha256: crate::files::sha256_hex(text.as_bytes()),
            labels,
        })
    }

    /// Label names in index order.
    pub fn label_names(&self) -> Vec<String> {
        self.labels.iter().map(|l| l.name.clone()).collect()
    }

    /// The recipe of a label by name.
    pub fn get(&self, name: &str) -> Option<&LabelRecipe> {
        self.labels.iter().find(|l| l.name == name)
    }
}

fn invalid(file: &str, label: &str, message: String) -> RecipeError {
    RecipeError::Invalid {
        file: file.to_string(),
        label: label.to_string(),
        message,
    }
}

fn resolve_label(raw: RawLabel, file: &str, names: &[String]) -> Result<LabelRecipe, RecipeError> {
    let label = raw.name.clone();
    let valid_name = !label.is_empty()
        && label
            .chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
    if !valid_name {
        return Err(invalid(
            file,
            &label,
            "label names use lowercase letters, digits and '_' only".to_string(),
        ));
    }
    if raw.weights.is_empty() {
        return Err(invalid(file, &label, "`weights` is empty".to_string()));
    }
    let mut weights: BTreeMap<usize, ShapeWeight> = BTreeMap::new();
    for (key, &w) in &raw.weights {
        if !(w.is_finite() && w > 0.0 && w <= 1.0) {
            return Err(invalid(
                file,
                &label,
                format!("weight of `{key}` is {w}, must be in (0, 1]"),
            ));
        }
        for idx in expand_shape(key, names).ok_or_else(|| RecipeError::UnknownShape {
            file: file.to_string(),
            label: label.clone(),
            shape: key.clone(),
        })? {
            let entry = ShapeWeight {
                shape: idx,
                name: names[idx].clone(),
                weight: w as f32,
                lag: 0.0,
            };
            if weights.insert(idx, entry).is_some() {
                return Err(invalid(
                    file,
                    &label,
                    format!("shape `{}` given twice", names[idx]),
                ));
            }
        }
    }
    for (key, &lag) in &raw.lag {
        if !(lag.is_finite() && lag.abs() <= MAX_LAG as f64) {
            return Err(invalid(
                file,
                &label,
                format!("lag of `{key}` is {lag}, must be in [-{MAX_LAG}, {MAX_LAG}]"),
            ));
        }
        let idxs = expand_shape(key, names).ok_or_else(|| RecipeError::UnknownShape {
            file: file.to_string(),
            label: label.clone(),
            shape: key.clone(),
        })?;
        for idx in idxs {
            let entry = weights.get_mut(&idx).ok_or_else(|| {
                invalid(
                    file,
                    &label,
                    format!("lag given for `{key}`, which has no weight"),
                )
            })?;
            entry.lag = lag as f32;
        }
    }
    check_correctives(file, &label, &weights, names)?;
    Ok(LabelRecipe {
        name: label,
        why: raw.why,
        weights: weights.into_values().collect(),
    })
}

/// The corrective rule: mouthClose only with jawOpen, never above it, no own lag.
fn check_correctives(
    file: &str,
    label: &str,
    weights: &BTreeMap<usize, ShapeWeight>,
    names: &[String],
) -> Result<(), RecipeError> {
    for &(corrective, driver) in CORRECTIVES {
        let Some(c) = weights.values().find(|w| w.name == corrective) else {
            continue;
        };
        let d = weights.values().find(|w| w.name == driver);
        match d {
            None if names.iter().any(|n| n == driver) => {
                return Err(invalid(
                    file,
                    label,
                    format!("`{corrective}` needs `{driver}`"),
                ));
            }
            Some(d) if c.weight > d.weight => {
                return Err(invalid(
                    file,
                    label,
                    format!(
                        "`{corrective}` ({}) must not exceed `{driver}` ({})",
                        c.weight, d.weight
                    ),
                ));
            }
            _ => {}
        }
        if c.lag != 0.0 {
            return Err(invalid(
                file,
                label,
                format!("`{corrective}` follows `{driver}`'s timing and takes no lag"),
            ));
        }
    }
    Ok(())
}

/// An exact shape name, or a side-less base name for both `_L` and `_R`.
fn expand_shape(key: &str, names: &[String]) -> Option<Vec<usize>> {
    if let Some(i) = names.iter().position(|n| n == key) {
        return Some(vec![i]);
    }
    let l = names.iter().position(|n| *n == format!("{key}_L"))?;
    let r = names.iter().position(|n| *n == format!("{key}_R"))?;
    Some(vec![l, r])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 55 ARKit names of the ICT model, in its order.
    pub(crate) fn ict_names() -> Vec<String> {
        let sided = [
            "browDown",
            "browInnerUp",
            "browOuterUp",
            "cheekPuff",
            "cheekRaiser",
            "cheekSquint",
            "eyeBlink",
            "eyeLookDown",
            "eyeLookIn",
            "eyeLookOut",
            "eyeLookUp",
            "eyeSquint",
            "eyeWide",
        ];
        let mut v: Vec<String> = sided
            .iter()
            .flat_map(|s| [format!("{s}_L"), format!("{s}_R")])
            .collect();
        for s in ["jawForward", "jawLeft", "jawOpen", "jawRight", "mouthClose"] {
            v.push(s.to_string());
        }
        for s in ["mouthDimple", "mouthFrown"] {
            v.push(format!("{s}_L"));
            v.push(format!("{s}_R"));
        }
        v.push("mouthFunnel".into());
        v.push("mouthLeft".into());
        v.extend(
            [
                "mouthLowerDown_L",
                "mouthLowerDown_R",
                "mouthPress_L",
                "mouthPress_R",
            ]
            .map(String::from),
        );
        for s in [
            "mouthPucker",
            "mouthRight",
            "mouthRollLower",
            "mouthRollUpper",
            "mouthShrugLower",
            "mouthShrugUpper",
        ] {
            v.push(s.to_string());
        }
        for s in ["mouthSmile", "mouthStretch", "mouthUpperUp", "noseSneer"] {
            v.push(format!("{s}_L"));
            v.push(format!("{s}_R"));
        }
        v
    }

    const EXPECTED: [&str; 18] = [
        "bareteeth",
        "cheeks_in",
        "eyebrow",
        "high_smile",
        "lips_back",
        "lips_up",
        "mouth_down",
        "mouth_extreme",
        "mouth_middle",
        "mouth_open",
        "mouth_side",
        "mouth_up",
        "happy",
        "sad",
        "surprise",
        "anger",
        "disgust",
        "fear",
    ];

    #[test]
    fn ict_names_has_55() {
        assert_eq!(ict_names().len(), 55);
    }

    #[test]
    fn embedded_recipes_have_the_18_labels_in_order() {
        let names = ict_names();
        let book = RecipeBook::embedded(&names).unwrap();
        assert_eq!(book.label_names(), EXPECTED);
        for l in &book.labels {
            assert!(!l.why.trim().is_empty(), "{} has no reason", l.name);
            assert!(l.weights.windows(2).all(|w| w[0].shape < w[1].shape));
        }
        let smile = book.get("high_smile").unwrap();
        let l = names.iter().position(|n| n == "mouthSmile_L").unwrap();
        let r = names.iter().position(|n| n == "mouthSmile_R").unwrap();
        assert_eq!(smile.weight_of(l), 1.0);
        assert_eq!(smile.weight_of(r), 1.0);
        let cheeks = book.get("cheeks_in").unwrap();
        let close = names.iter().position(|n| n == "mouthClose").unwrap();
        let jaw = names.iter().position(|n| n == "jawOpen").unwrap();
        assert!(cheeks.weight_of(close) > 0.0 && cheeks.weight_of(close) <= cheeks.weight_of(jaw));
    }

    #[test]
    fn unknown_shape_names_file_label_and_shape() {
        let text = "[[label]]\nname = \"x\"\nwhy = \"t\"\nweights = { mouthSmiel = 0.5 }\n";
        let err = RecipeBook::parse(text, "my.toml", &ict_names()).unwrap_err();
        assert!(
            matches!(&err, RecipeError::UnknownShape { shape, label, .. } if shape == "mouthSmiel" && label == "x")
        );
        let msg = err.to_string();
        assert!(
            msg.contains("my.toml") && msg.contains("`x`") && msg.contains("mouthSmiel"),
            "{msg}"
        );
        let lag = "[[label]]\nname = \"x\"\nwhy = \"t\"\nweights = { jawOpen = 0.5 }\nlag = { jawOpn = 0.1 }\n";
        assert!(matches!(
            RecipeBook::parse(lag, "f", &ict_names()),
            Err(RecipeError::UnknownShape { .. })
        ));
    }

    #[test]
    fn malformed_files_are_errors() {
        let names = ict_names();
        for (text, what) in [
            ("[[label]\nname = 1", "syntax"),
            (
                "[[label]]\nname = \"x\"\nweights = { jawOpen = 0.5 }\n",
                "missing why",
            ),
            (
                "[[label]]\nname = \"x\"\nwhy = \"t\"\nweights = { jawOpen = \"a\" }\n",
                "string weight",
            ),
            (
                "[[label]]\nname = \"x\"\nwhy = \"t\"\nwieghts = { jawOpen = 0.5 }\n",
                "unknown key",
            ),
            ("", "empty file"),
        ] {
            let err = RecipeBook::parse(text, "bad.toml", &names).unwrap_err();
            assert!(
                matches!(err, RecipeError::Malformed { .. }),
                "{what}: {err}"
            );
            assert!(err.to_string().contains("bad.toml"), "{what}: {err}");
        }
    }

    #[test]
    fn invalid_recipes_are_errors() {
        let names = ict_names();
        let cases = [
            "weights = { jawOpen = 1.5 }",
            "weights = { jawOpen = 0.0 }",
            "weights = { }",
            "weights = { mouthSmile = 0.5, mouthSmile_L = 0.4 }",
            "weights = { mouthClose = 0.3 }",
            "weights = { mouthClose = 0.5, jawOpen = 0.3 }",
            "weights = { mouthClose = 0.2, jawOpen = 0.3 }\nlag = { mouthClose = 0.1 }",
            "weights = { jawOpen = 0.3 }\nlag = { jawOpen = 0.5 }",
            "weights = { jawOpen = 0.3 }\nlag = { mouthSmile = 0.1 }",
        ];
        for body in cases {
            let text = format!("[[label]]\nname = \"x\"\nwhy = \"t\"\n{body}\n");
            let err = RecipeBook::parse(&text, "f.toml", &names).unwrap_err();
            assert!(matches!(err, RecipeError::Invalid { .. }), "{body}: {err}");
        }
        let twice = "[[label]]\nname = \"x\"\nwhy = \"t\"\nweights = { jawOpen = 0.3 }\n".repeat(2);
        assert!(matches!(
            RecipeBook::parse(&twice, "f", &names),
            Err(RecipeError::Invalid { .. })
        ));
        let bad_name =
            "[[label]]\nname = \"Big Smile\"\nwhy = \"t\"\nweights = { jawOpen = 0.3 }\n";
        assert!(matches!(
            RecipeBook::parse(bad_name, "f", &names),
            Err(RecipeError::Invalid { .. })
        ));
    }

    #[test]
    fn missing_file_is_an_io_error() {
        let err =
            RecipeBook::load(Path::new("/nonexistent/labels.toml"), &ict_names()).unwrap_err();
        assert!(matches!(err, RecipeError::Io { .. }));
        assert!(err.to_string().contains("/nonexistent/labels.toml"));
    }

    #[test]
    fn side_less_names_expand_and_lags_apply() {
        let names = ict_names();
        let text = "[[label]]\nname = \"x\"\nwhy = \"t\"\nweights = { browDown = 0.4, jawOpen = 0.3 }\nlag = { browDown = -0.1 }\n";
        let book = RecipeBook::parse(text, "f", &names).unwrap();
        let w = &book.labels[0].weights;
        assert_eq!(w.len(), 3);
        assert_eq!(w[0].name, "browDown_L");
        assert_eq!(w[1].name, "browDown_R");
        assert_eq!(w[0].lag, -0.1);
        assert_eq!(w[2].name, "jawOpen");
        assert_eq!(w[2].lag, 0.0);
    }
}
