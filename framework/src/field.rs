//! Particle fields: the typed columns of the [`Store`](crate::Store) and their declarations.
//!
//! A field is named, typed and carries its SI unit. Stages declare the fields they need with
//! a [`FieldSpec`]; the store creates each column once, and every later declaration of the
//! same name must agree on the type.

use std::marker::PhantomData;

use glam::Vec3;
use serde::{Deserialize, Serialize};

/// Element type of a column. Every type is 4-byte based so that a column can be mirrored in a
/// GPU storage buffer without conversion.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldKind {
    /// One `f32` per particle.
    F32,
    /// Three `f32` per particle (`glam::Vec3`).
    Vec3,
    /// One `u32` per particle (flags, enums, indices).
    U32,
}

impl FieldKind {
    /// Bytes per particle of a column of this kind.
    pub fn bytes(self) -> usize {
        match self {
            FieldKind::F32 | FieldKind::U32 => 4,
            FieldKind::Vec3 => 12,
        }
    }
}

/// Declaration of a particle field.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct FieldSpec {
    /// Column name, e.g. `"temperature"`.
    pub name: &'static str,
    /// Element type.
    pub kind: FieldKind,
    /// SI unit, e.g. `"K"`, `"m^3"`, `"-"` for dimensionless.
    pub unit: &'static str,
    /// One-line meaning.
    pub doc: &'static str,
    /// Value given to particles created without an explicit value.
    pub default: Value,
}

impl FieldSpec {
    /// A scalar `f32` field with a default value.
    pub const fn f32(
        name: &'static str,
        unit: &'static str,
        doc: &'static str,
        default: f32,
    ) -> Self {
        FieldSpec {
            name,
            kind: FieldKind::F32,
            unit,
            doc,
            default: Value::F32(default),
        }
    }
    /// A `Vec3` field defaulting to zero.
    pub const fn vec3(name: &'static str, unit: &'static str, doc: &'static str) -> Self {
        FieldSpec {
            name,
            kind: FieldKind::Vec3,
            unit,
            doc,
            default: Value::Vec3(Vec3::ZERO),
        }
    }
    /// A `u32` field with a default value.
    pub const fn u32(
        name: &'static str,
        unit: &'static str,
        doc: &'static str,
        default: u32,
    ) -> Self {
        FieldSpec {
            name,
            kind: FieldKind::U32,
            unit,
            doc,
            default: Value::U32(default),
        }
    }
}

/// A typed handle on a particle field, declared once as a constant: its [`FieldSpec`] (name,
/// unit, meaning, default) and, in its type, the element type of its column. Declaring it in a
/// stage's [`StageInfo`](crate::StageInfo) (`.reads(&[&MASS])`) registers the spec, and
/// `ctx.read(&MASS)` gives a `[f32]` slice: a mistyped access does not compile.
pub struct Field<T> {
    spec: FieldSpec,
    _element: PhantomData<fn() -> T>,
}

impl<T> Clone for Field<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for Field<T> {}

impl<T> std::fmt::Debug for Field<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.spec.fmt(f)
    }
}

impl Field<f32> {
    /// A scalar `f32` field with a default value.
    pub const fn f32(
        name: &'static str,
        unit: &'static str,
        doc: &'static str,
        default: f32,
    ) -> Self {
        Field::of(FieldSpec::f32(name, unit, doc, default))
    }
}

impl Field<Vec3> {
    /// A `Vec3` field defaulting to zero.
    pub const fn vec3(name: &'static str, unit: &'static str, doc: &'static str) -> Self {
        Field::of(FieldSpec::vec3(name, unit, doc))
    }
}

impl Field<u32> {
    /// A `u32` field with a default value.
    pub const fn u32(
        name: &'static str,
        unit: &'static str,
        doc: &'static str,
        default: u32,
    ) -> Self {
        Field::of(FieldSpec::u32(name, unit, doc, default))
    }
}

impl<T> Field<T> {
    const fn of(spec: FieldSpec) -> Self {
        Field {
            spec,
            _element: PhantomData,
        }
    }
    /// Its declaration.
    pub const fn spec(&self) -> FieldSpec {
        self.spec
    }
}

impl<T> std::ops::Deref for Field<T> {
    type Target = FieldSpec;
    fn deref(&self) -> &FieldSpec {
        &self.spec
    }
}

/// Anything that declares a field: a typed [`Field`], or a bare [`FieldSpec`] (for fields
/// whose type is only known at run time). What [`StageInfo::reads`](crate::StageInfo::reads)
/// and its siblings take.
pub trait Declares {
    /// The field's declaration.
    fn field_spec(&self) -> FieldSpec;
}

impl<T> Declares for Field<T> {
    fn field_spec(&self) -> FieldSpec {
        self.spec
    }
}

impl Declares for FieldSpec {
    fn field_spec(&self) -> FieldSpec {
        *self
    }
}

/// One value of a field, used to initialise particles.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub enum Value {
    /// A scalar.
    F32(f32),
    /// A vector.
    Vec3(Vec3),
    /// An unsigned integer.
    U32(u32),
}

impl Value {
    /// The kind of this value.
    pub fn kind(&self) -> FieldKind {
        match self {
            Value::F32(_) => FieldKind::F32,
            Value::Vec3(_) => FieldKind::Vec3,
            Value::U32(_) => FieldKind::U32,
        }
    }
}

impl From<f32> for Value {
    fn from(v: f32) -> Self {
        Value::F32(v)
    }
}
impl From<Vec3> for Value {
    fn from(v: Vec3) -> Self {
        Value::Vec3(v)
    }
}
impl From<u32> for Value {
    fn from(v: u32) -> Self {
        Value::U32(v)
    }
}

/// Storage of one column.
#[derive(Clone, Debug, PartialEq)]
pub enum ColumnData {
    /// Scalars.
    F32(Vec<f32>),
    /// Vectors.
    Vec3(Vec<Vec3>),
    /// Unsigned integers.
    U32(Vec<u32>),
}

impl ColumnData {
    /// An empty column of a kind.
    pub fn new(kind: FieldKind) -> Self {
        match kind {
            FieldKind::F32 => ColumnData::F32(Vec::new()),
            FieldKind::Vec3 => ColumnData::Vec3(Vec::new()),
            FieldKind::U32 => ColumnData::U32(Vec::new()),
        }
    }
    /// Number of particles stored.
    pub fn len(&self) -> usize {
        match self {
            ColumnData::F32(v) => v.len(),
            ColumnData::Vec3(v) => v.len(),
            ColumnData::U32(v) => v.len(),
        }
    }
    /// Whether the column is empty.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The raw little-endian bytes (what a device mirror holds: `f32`, `u32`, or three `f32`
    /// per vector, tightly packed).
    pub fn as_bytes(&self) -> &[u8] {
        match self {
            ColumnData::F32(v) => bytemuck::cast_slice(v),
            ColumnData::Vec3(v) => bytemuck::cast_slice(v),
            ColumnData::U32(v) => bytemuck::cast_slice(v),
        }
    }
    /// Overwrites the data from raw bytes of the same length (a download).
    pub(crate) fn copy_from_bytes(&mut self, bytes: &[u8]) {
        let dst: &mut [u8] = match self {
            ColumnData::F32(v) => bytemuck::cast_slice_mut(v),
            ColumnData::Vec3(v) => bytemuck::cast_slice_mut(v),
            ColumnData::U32(v) => bytemuck::cast_slice_mut(v),
        };
        dst.copy_from_slice(bytes);
    }
    /// Appends one value; the caller guarantees the kinds match.
    pub(crate) fn push(&mut self, v: Value) {
        match (self, v) {
            (ColumnData::F32(c), Value::F32(x)) => c.push(x),
            (ColumnData::Vec3(c), Value::Vec3(x)) => c.push(x),
            (ColumnData::U32(c), Value::U32(x)) => c.push(x),
            (c, v) => unreachable!("column kind {:?} given {:?}", c.kind(), v.kind()),
        }
    }
    /// Removes element `i`, moving the last element into its place.
    pub(crate) fn swap_remove(&mut self, i: usize) {
        match self {
            ColumnData::F32(c) => {
                c.swap_remove(i);
            }
            ColumnData::Vec3(c) => {
                c.swap_remove(i);
            }
            ColumnData::U32(c) => {
                c.swap_remove(i);
            }
        }
    }
    /// The kind stored.
    pub fn kind(&self) -> FieldKind {
        match self {
            ColumnData::F32(_) => FieldKind::F32,
            ColumnData::Vec3(_) => FieldKind::Vec3,
            ColumnData::U32(_) => FieldKind::U32,
        }
    }
}

/// Where the fresh copy of a column lives. Every write makes a new version of the column; a
/// side holds the latest version or is stale. A host write makes the device copy stale and
/// the other way round; a copy is needed only when a stage on one side touches a column that
/// is stale there (see [`crate::residency`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Freshness {
    /// Version held by the host copy.
    pub host: u64,
    /// Version held by the device copy; `None` while the column has never been uploaded.
    pub device: Option<u64>,
}

impl Freshness {
    /// The newest version on either side.
    pub fn latest(&self) -> u64 {
        self.host.max(self.device.unwrap_or(0))
    }
    /// Records a host write.
    pub fn host_written(&mut self) {
        self.host = self.latest() + 1;
    }
    /// Records a device write (a kernel wrote the device copy).
    pub fn device_written(&mut self) {
        self.device = Some(self.latest() + 1);
    }
    /// Whether a device reader would first need an upload.
    pub fn device_stale(&self) -> bool {
        self.device != Some(self.latest())
    }
    /// Whether a host reader would first need a download.
    pub fn host_stale(&self) -> bool {
        self.host != self.latest()
    }
    /// Records an upload: the device holds the host's version.
    pub fn uploaded(&mut self) {
        self.device = Some(self.host);
    }
    /// Records a download: the host holds the device's version.
    pub fn downloaded(&mut self) {
        if let Some(d) = self.device {
            self.host = d;
        }
    }
}

/// A column and its bookkeeping.
#[derive(Clone, Debug)]
pub struct Column {
    /// Its declaration.
    pub spec: FieldSpec,
    /// Its data (host copy).
    pub data: ColumnData,
    /// Host/device freshness.
    pub freshness: Freshness,
}

/// Element types that can be stored in a column, for typed access.
pub trait Element: Copy + Send + Sync + 'static {
    /// The kind of column holding this type.
    const KIND: FieldKind;
    /// The typed slice of a column of this kind.
    fn slice(data: &ColumnData) -> Option<&[Self]>;
    /// The typed mutable vector of a column of this kind.
    fn vec_mut(data: &mut ColumnData) -> Option<&mut Vec<Self>>;
}

macro_rules! element {
    ($t:ty, $variant:ident) => {
        impl Element for $t {
            const KIND: FieldKind = FieldKind::$variant;
            fn slice(data: &ColumnData) -> Option<&[Self]> {
                match data {
                    ColumnData::$variant(v) => Some(v),
                    _ => None,
                }
            }
            fn vec_mut(data: &mut ColumnData) -> Option<&mut Vec<Self>> {
                match data {
                    ColumnData::$variant(v) => Some(v),
                    _ => None,
                }
            }
        }
    };
}
element!(f32, F32);
element!(Vec3, Vec3);
element!(u32, U32);
