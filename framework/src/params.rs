//! A stage's parameter table ([`ParamDoc`], with the values each accepts) and the checks that
//! read it ([`Checks`]): one table drives both `icemelt stages` and `validate`.

use std::fmt;

/// A parameter value that is out of range.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamError {
    /// Parameter name (a path inside the stage's params, e.g. `"h"` or `"source.size"`).
    pub field: String,
    /// What is wrong and what would be accepted.
    pub message: String,
}

impl fmt::Display for ParamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}

/// Collects parameter checks.
#[derive(Debug, Default)]
pub struct Checks(pub Vec<ParamError>);

impl Checks {
    /// Requires `lo <= v <= hi` and finite; `unit` is shown in the message.
    pub fn range(&mut self, field: &str, v: f64, lo: f64, hi: f64, unit: &str) -> &mut Self {
        if !v.is_finite() || v < lo || v > hi {
            self.0.push(ParamError {
                field: field.to_string(),
                message: format!("must be a finite number in [{lo}, {hi}] {unit}; got {v}"),
            });
        }
        self
    }
    /// Requires a finite number strictly greater than `lo`.
    pub fn above(&mut self, field: &str, v: f64, lo: f64, unit: &str) -> &mut Self {
        if !v.is_finite() || v <= lo {
            self.0.push(ParamError {
                field: field.to_string(),
                message: format!("must be a finite number greater than {lo} {unit}; got {v}"),
            });
        }
        self
    }
    /// Checks `v` against the entry `name` of a stage's parameter table (its
    /// [`StageType::PARAMS`](crate::StageType::PARAMS)): the range there is the one `icemelt stages` shows.
    pub fn param(&mut self, table: &[ParamDoc], name: &str, v: f64) -> &mut Self {
        match table.iter().find(|p| p.name == name) {
            Some(p) => match p.accepts {
                Accepts::Any => self,
                Accepts::Range(lo, hi) => self.range(name, v, lo, hi, p.unit),
                Accepts::Above(lo) => self.above(name, v, lo, p.unit),
            },
            None => self.fail(
                name,
                "is not in the stage's parameter table (a defect of the stage: add it to PARAMS)",
            ),
        }
    }
    /// Adds an arbitrary failed check.
    pub fn fail(&mut self, field: &str, message: impl Into<String>) -> &mut Self {
        self.0.push(ParamError {
            field: field.to_string(),
            message: message.into(),
        });
        self
    }
    /// The result.
    pub fn finish(&mut self) -> Result<(), Vec<ParamError>> {
        if self.0.is_empty() {
            Ok(())
        } else {
            Err(std::mem::take(&mut self.0))
        }
    }
}

/// Documentation of one parameter, shown by `icemelt stages`, and the values it accepts,
/// checked by [`Checks::param`]: one table per stage drives both. The default value is taken
/// from the type's `Default`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParamDoc {
    /// Field name as written in a scene (`a.b` for a field `b` inside `a`, `a.V.b` inside the
    /// variant `V` of `a`).
    pub name: &'static str,
    /// SI unit, or `"-"`.
    pub unit: &'static str,
    /// Meaning (the accepted values are in `accepts`).
    pub doc: &'static str,
    /// The numbers accepted.
    pub accepts: Accepts,
}

/// The numbers a parameter accepts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Accepts {
    /// Anything its type holds (or a rule `validate` states in words).
    Any,
    /// A finite number in `[lo, hi]`.
    Range(f64, f64),
    /// A finite number greater than `lo`.
    Above(f64),
}

impl ParamDoc {
    /// A parameter that accepts anything its type holds.
    pub const fn new(name: &'static str, unit: &'static str, doc: &'static str) -> Self {
        ParamDoc {
            name,
            unit,
            doc,
            accepts: Accepts::Any,
        }
    }
    /// Accepts a finite number in `[lo, hi]`.
    pub const fn range(mut self, lo: f64, hi: f64) -> Self {
        self.accepts = Accepts::Range(lo, hi);
        self
    }
    /// Accepts a finite number greater than `lo`.
    pub const fn above(mut self, lo: f64) -> Self {
        self.accepts = Accepts::Above(lo);
        self
    }
}
