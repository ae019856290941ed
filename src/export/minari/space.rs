//! Gymnasium spaces as Minari serialises them in `metadata.json` (`minari.serialization`): a
//! JSON object per space — `Box` (dtype, shape, low, high), `Discrete` (n, start),
//! `MultiDiscrete` (nvec, start, dtype), `MultiBinary` (n), `Dict` (subspaces) — parsed into
//! `Space` and written back. Python's `json` writes unbounded Box limits as the bare tokens
//! `Infinity` / `-Infinity`, which strict JSON (and `serde_json`) does not know: `parse` turns
//! them into numbers first, `to_json` writes them the same way.
//!
//! Spaces hbl has no place for (`Tuple`, `Text`, `Graph`, `Sequence`, nested `Dict`s) are
//! refused by `parse` with a message naming the space.

use serde_json::Value;

/// A numeric element type of a space, by its NumPy name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NumType {
    F32,
    F64,
    I8,
    I16,
    I32,
    I64,
    U8,
    U16,
    U32,
    U64,
    Bool,
}

impl NumType {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "float32" => NumType::F32,
            "float64" => NumType::F64,
            "int8" => NumType::I8,
            "int16" => NumType::I16,
            "int32" => NumType::I32,
            "int64" => NumType::I64,
            "uint8" => NumType::U8,
            "uint16" => NumType::U16,
            "uint32" => NumType::U32,
            "uint64" => NumType::U64,
            "bool" => NumType::Bool,
            _ => return None,
        })
    }

    /// The NumPy name (`float32`, `int64`, ...).
    pub fn name(self) -> &'static str {
        match self {
            NumType::F32 => "float32",
            NumType::F64 => "float64",
            NumType::I8 => "int8",
            NumType::I16 => "int16",
            NumType::I32 => "int32",
            NumType::I64 => "int64",
            NumType::U8 => "uint8",
            NumType::U16 => "uint16",
            NumType::U32 => "uint32",
            NumType::U64 => "uint64",
            NumType::Bool => "bool",
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, NumType::F32 | NumType::F64)
    }
}

/// One Gymnasium space (a `Dict`'s subspaces are leaves: hbl takes one level).
#[derive(Debug, Clone, PartialEq)]
pub enum Space {
    Box {
        dtype: NumType,
        shape: Vec<usize>,
        /// Row-major, `shape.iter().product()` values each.
        low: Vec<f64>,
        high: Vec<f64>,
    },
    Discrete {
        n: i64,
        start: i64,
    },
    MultiDiscrete {
        dtype: NumType,
        nvec: Vec<i64>,
        start: Vec<i64>,
    },
    MultiBinary {
        n: usize,
    },
    Dict(Vec<(String, Space)>),
}

impl Space {
    /// Values of one sample, flattened (a `Dict`: its subspaces' in key order).
    pub fn flat_len(&self) -> usize {
        match self {
            Space::Box { shape, .. } => shape.iter().product(),
            Space::Discrete { .. } => 1,
            Space::MultiDiscrete { nvec, .. } => nvec.len(),
            Space::MultiBinary { n } => *n,
            Space::Dict(subs) => subs.iter().map(|(_, s)| s.flat_len()).sum(),
        }
    }

    /// The type word Minari writes (`Box`, `Discrete`, ...).
    pub fn kind(&self) -> &'static str {
        match self {
            Space::Box { .. } => "Box",
            Space::Discrete { .. } => "Discrete",
            Space::MultiDiscrete { .. } => "MultiDiscrete",
            Space::MultiBinary { .. } => "MultiBinary",
            Space::Dict(_) => "Dict",
        }
    }

    /// An RGB image as hbl stores it: `uint8` `(height, width, 3)` over `0..=255`. Returns
    /// `(height_px, width_px)`.
    pub fn rgb_image(&self) -> Option<(u32, u32)> {
        match self {
            Space::Box {
                dtype: NumType::U8,
                shape,
                low,
                high,
            } if shape.len() == 3
                && shape[2] == 3
                && low.iter().all(|&v| v == 0.0)
                && high.iter().all(|&v| v == 255.0) =>
            {
                Some((u32::try_from(shape[0]).ok()?, u32::try_from(shape[1]).ok()?))
            }
            _ => None,
        }
    }

    /// A `uint8` RGB image space of this size.
    pub fn image(height_px: u32, width_px: u32) -> Self {
        let n = height_px as usize * width_px as usize * 3;
        Space::Box {
            dtype: NumType::U8,
            shape: vec![height_px as usize, width_px as usize, 3],
            low: vec![0.0; n],
            high: vec![255.0; n],
        }
    }

    /// A short description: `Box(float32, [6])`, `Discrete(2)`, `Dict(rgb: Box(...), ...)`.
    pub fn describe(&self) -> String {
        match self {
            Space::Box { dtype, shape, .. } => format!("Box({}, {shape:?})", dtype.name()),
            Space::Discrete { n, start: 0 } => format!("Discrete({n})"),
            Space::Discrete { n, start } => format!("Discrete({n}, start={start})"),
            Space::MultiDiscrete { nvec, .. } => format!("MultiDiscrete({nvec:?})"),
            Space::MultiBinary { n } => format!("MultiBinary({n})"),
            Space::Dict(subs) => {
                let parts: Vec<String> = subs
                    .iter()
                    .map(|(k, s)| format!("{k}: {}", s.describe()))
                    .collect();
                format!("Dict({})", parts.join(", "))
            }
        }
    }

    /// Minari's JSON text of this space (what `serialize_space` writes).
    pub fn to_json(&self) -> String {
        let mut out = String::new();
        self.write_json(&mut out);
        out
    }

    fn write_json(&self, out: &mut String) {
        match self {
            Space::Box {
                dtype,
                shape,
                low,
                high,
            } => {
                out.push_str(&format!(
                    "{{\"type\": \"Box\", \"dtype\": \"{}\", \"shape\": {:?}, \"low\": ",
                    dtype.name(),
                    shape
                ));
                write_nested(out, shape, low, *dtype);
                out.push_str(", \"high\": ");
                write_nested(out, shape, high, *dtype);
                out.push('}');
            }
            Space::Discrete { n, start } => out.push_str(&format!(
                "{{\"type\": \"Discrete\", \"dtype\": \"int64\", \"start\": {start}, \"n\": {n}}}"
            )),
            Space::MultiDiscrete { dtype, nvec, start } => out.push_str(&format!(
                "{{\"type\": \"MultiDiscrete\", \"dtype\": \"{}\", \"nvec\": {nvec:?}, \"start\": {start:?}}}",
                dtype.name()
            )),
            Space::MultiBinary { n } => {
                out.push_str(&format!("{{\"type\": \"MultiBinary\", \"n\": {n}}}"))
            }
            Space::Dict(subs) => {
                out.push_str("{\"type\": \"Dict\", \"subspaces\": {");
                for (i, (k, s)) in subs.iter().enumerate() {
                    if i > 0 {
                        out.push_str(", ");
                    }
                    out.push_str(&Value::String(k.clone()).to_string());
                    out.push_str(": ");
                    s.write_json(out);
                }
                out.push_str("}}");
            }
        }
    }

    /// Parses Minari's JSON text of a space; the error names what hbl cannot take.
    pub fn parse(text: &str) -> Result<Self, String> {
        let value: Value = serde_json::from_str(&python_tokens_to_json(text))
            .map_err(|e| format!("not a serialised space ({e})"))?;
        Self::from_value(&value, true)
    }

    fn from_value(v: &Value, top: bool) -> Result<Self, String> {
        let kind = v.get("type").and_then(Value::as_str).unwrap_or("");
        let dtype = |default: &str| -> Result<NumType, String> {
            let name = v.get("dtype").and_then(Value::as_str).unwrap_or(default);
            NumType::parse(name).ok_or_else(|| format!("a {kind} space of dtype {name}"))
        };
        let ints = |key: &str| -> Result<Vec<i64>, String> {
            let mut out = Vec::new();
            flatten_numbers(v.get(key).unwrap_or(&Value::Null), &mut out)
                .ok_or_else(|| format!("a {kind} space without a numeric {key}"))?;
            Ok(out.into_iter().map(|x| x as i64).collect())
        };
        match kind {
            "Box" => {
                let shape: Vec<usize> = v
                    .get("shape")
                    .and_then(Value::as_array)
                    .and_then(|a| a.iter().map(|x| x.as_u64().map(|n| n as usize)).collect())
                    .ok_or("a Box space without a shape")?;
                let n = shape
                    .iter()
                    .try_fold(1usize, |n, &d| n.checked_mul(d))
                    .ok_or_else(|| format!("a Box space of shape {shape:?}, too many values"))?;
                let mut bounds = [Vec::new(), Vec::new()];
                for (key, out) in ["low", "high"].iter().zip(bounds.iter_mut()) {
                    flatten_numbers(v.get(*key).unwrap_or(&Value::Null), out)
                        .ok_or_else(|| format!("a Box space without numeric {key}"))?;
                    if out.len() != n {
                        return Err(format!(
                            "a Box space of shape {shape:?} with {} {key} values",
                            out.len()
                        ));
                    }
                }
                let [low, high] = bounds;
                Ok(Space::Box {
                    dtype: dtype("float32")?,
                    shape,
                    low,
                    high,
                })
            }
            "Discrete" => Ok(Space::Discrete {
                n: v.get("n")
                    .and_then(Value::as_i64)
                    .ok_or("a Discrete space without n")?,
                start: v.get("start").and_then(Value::as_i64).unwrap_or(0),
            }),
            "MultiDiscrete" => {
                let nvec = ints("nvec")?;
                let start = match v.get("start") {
                    Some(_) => ints("start")?,
                    None => vec![0; nvec.len()],
                };
                if start.len() != nvec.len() {
                    return Err(
                        "a MultiDiscrete space whose start and nvec differ in length".into(),
                    );
                }
                Ok(Space::MultiDiscrete {
                    dtype: dtype("int64")?,
                    nvec,
                    start,
                })
            }
            "MultiBinary" => match v.get("n") {
                Some(Value::Number(n)) if n.as_u64().is_some() => Ok(Space::MultiBinary {
                    n: n.as_u64().unwrap_or(0) as usize,
                }),
                _ => Err("a MultiBinary space of more than one dimension".into()),
            },
            "Dict" if top => {
                let subs = v
                    .get("subspaces")
                    .and_then(Value::as_object)
                    .ok_or("a Dict space without subspaces")?;
                let mut out = Vec::new();
                for (k, s) in subs {
                    let sub =
                        Self::from_value(s, false).map_err(|e| format!("{e} (Dict key {k:?})"))?;
                    out.push((k.clone(), sub));
                }
                Ok(Space::Dict(out))
            }
            "Dict" => Err("a Dict nested in a Dict".into()),
            "" => Err("a space without a type".into()),
            other => Err(format!("a {other} space")),
        }
    }
}

/// Writes `values` as nested lists of `shape` (scalars for shape `[]`), integers for integer
/// dtypes, Python's `Infinity` tokens for unbounded limits.
fn write_nested(out: &mut String, shape: &[usize], values: &[f64], dtype: NumType) {
    match shape.split_first() {
        None => out.push_str(&number(values.first().copied().unwrap_or(0.0), dtype)),
        Some((&n, rest)) => {
            let inner: usize = rest.iter().product();
            out.push('[');
            for i in 0..n {
                if i > 0 {
                    out.push_str(", ");
                }
                write_nested(out, rest, &values[i * inner..(i + 1) * inner], dtype);
            }
            out.push(']');
        }
    }
}

fn number(v: f64, dtype: NumType) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v.is_infinite() {
        if v > 0.0 { "Infinity" } else { "-Infinity" }.into()
    } else if dtype == NumType::Bool {
        if v != 0.0 { "true" } else { "false" }.into()
    } else if !dtype.is_float() {
        format!("{}", v as i64)
    } else {
        serde_json::Number::from_f64(v).map_or_else(|| "0.0".into(), |n| n.to_string())
    }
}

/// Appends every number of a (nested) JSON list, or of a scalar, to `out` (booleans as 0/1).
fn flatten_numbers(v: &Value, out: &mut Vec<f64>) -> Option<()> {
    match v {
        Value::Array(items) => items.iter().try_for_each(|x| flatten_numbers(x, out)),
        Value::Number(n) => {
            out.push(n.as_f64()?);
            Some(())
        }
        Value::Bool(b) => {
            out.push(f64::from(u8::from(*b)));
            Some(())
        }
        // The tokens `python_tokens_to_json` turned into strings.
        Value::String(s) => {
            out.push(match s.as_str() {
                INF => f64::INFINITY,
                NEG_INF => f64::NEG_INFINITY,
                NAN => f64::NAN,
                _ => return None,
            });
            Some(())
        }
        _ => None,
    }
}

const INF: &str = "\u{0}Infinity";
const NEG_INF: &str = "\u{0}-Infinity";
const NAN: &str = "\u{0}NaN";

/// Python's `json` text with its bare `Infinity`, `-Infinity` and `NaN` tokens (outside
/// strings) replaced by marker strings strict JSON takes.
fn python_tokens_to_json(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut in_string = false;
    let mut escaped = false;
    let mut rest = text;
    while let Some(c) = rest.chars().next() {
        if in_string {
            out.push(c);
            match (escaped, c) {
                (true, _) => escaped = false,
                (false, '\\') => escaped = true,
                (false, '"') => in_string = false,
                _ => {}
            }
            rest = &rest[c.len_utf8()..];
            continue;
        }
        let token = [("-Infinity", NEG_INF), ("Infinity", INF), ("NaN", NAN)]
            .into_iter()
            .find(|(t, _)| rest.starts_with(t));
        if let Some((t, marker)) = token {
            out.push_str(&Value::String(marker.into()).to_string());
            rest = &rest[t.len()..];
            continue;
        }
        if c == '"' {
            in_string = true;
        }
        out.push(c);
        rest = &rest[c.len_utf8()..];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cartpole_spaces_parse_with_pythons_infinity_and_write_back() {
        let text = r#"{"type": "Box", "dtype": "float32", "shape": [4], "low": [-4.800000190734863, -Infinity, -0.41887903213500977, -Infinity], "high": [4.800000190734863, Infinity, 0.41887903213500977, Infinity]}"#;
        let s = Space::parse(text).unwrap();
        let Space::Box { low, high, .. } = &s else {
            panic!("{s:?}")
        };
        assert_eq!(low[1], f64::NEG_INFINITY);
        assert_eq!(high[3], f64::INFINITY);
        assert_eq!(s.to_json(), text);
        assert_eq!(Space::parse(&s.to_json()).unwrap(), s);
        let d =
            Space::parse(r#"{"type": "Discrete", "dtype": "int64", "start": 0, "n": 2}"#).unwrap();
        assert_eq!(d, Space::Discrete { n: 2, start: 0 });
    }

    #[test]
    fn images_dicts_and_refusals() {
        let img = Space::image(64, 48);
        assert_eq!(img.rgb_image(), Some((64, 48)));
        assert_eq!(Space::parse(&img.to_json()).unwrap(), img);
        // Keys in Gymnasium's (sorted) order, as a parsed Dict has them.
        let dict = Space::Dict(vec![
            ("image".into(), img),
            (
                "state".into(),
                Space::MultiDiscrete {
                    dtype: NumType::I64,
                    nvec: vec![3, 4],
                    start: vec![0, 1],
                },
            ),
        ]);
        assert_eq!(Space::parse(&dict.to_json()).unwrap(), dict);
        assert_eq!(dict.flat_len(), 2 + 64 * 48 * 3);
        let text =
            Space::parse(r#"{"type": "Text", "max_length": 3, "min_length": 1, "charset": "ab"}"#);
        assert_eq!(text.unwrap_err(), "a Text space");
        let nested = format!(
            r#"{{"type": "Dict", "subspaces": {{"a": {}}}}}"#,
            dict.to_json()
        );
        assert!(Space::parse(&nested).unwrap_err().contains("nested"));
        // A key holding the token inside a string stays a string.
        let k = Space::parse(
            r#"{"type": "Dict", "subspaces": {"Infinity": {"type": "Discrete", "n": 2}}}"#,
        )
        .unwrap();
        assert_eq!(
            k,
            Space::Dict(vec![(
                "Infinity".into(),
                Space::Discrete { n: 2, start: 0 }
            )])
        );
    }
}
