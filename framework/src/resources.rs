//! Named per-run values that are not particle columns (a surface mesh, a density grid, ...),
//! and the f64 ledger of conserved totals.

use std::any::Any;
use std::cell::{Ref, RefCell, RefMut};
use std::collections::BTreeMap;

use thiserror::Error;

/// Errors of resource access.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ResourceError {
    /// No slot of that name (the stage did not declare it).
    #[error("no resource '{0}' (declare it in the stage's reads or writes)")]
    Unknown(String),
    /// The slot exists but nothing was stored yet.
    #[error("resource '{0}' has not been produced yet")]
    Empty(String),
    /// The stored value has another type.
    #[error("resource '{0}' holds another type than the one asked for")]
    WrongType(String),
    /// Already borrowed.
    #[error("resource '{0}' is already borrowed")]
    Borrowed(String),
}

type Slot = RefCell<Option<Box<dyn Any + Send>>>;

/// Resource slots, created for every resource some live stage declares.
#[derive(Default)]
pub struct Resources {
    slots: BTreeMap<String, Slot>,
}

impl std::fmt::Debug for Resources {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_list().entries(self.slots.keys()).finish()
    }
}

impl Resources {
    /// Creates an empty slot (idempotent).
    pub fn declare(&mut self, name: &str) {
        self.slots.entry(name.to_string()).or_default();
    }

    fn slot(&self, name: &str) -> Result<&Slot, ResourceError> {
        self.slots
            .get(name)
            .ok_or_else(|| ResourceError::Unknown(name.into()))
    }

    /// Whether the slot holds a value.
    pub fn is_set(&self, name: &str) -> bool {
        self.slots.get(name).is_some_and(|s| s.borrow().is_some())
    }

    /// Shared access to a stored value.
    pub fn get<T: Any>(&self, name: &str) -> Result<Ref<'_, T>, ResourceError> {
        let b = self
            .slot(name)?
            .try_borrow()
            .map_err(|_| ResourceError::Borrowed(name.into()))?;
        if b.is_none() {
            return Err(ResourceError::Empty(name.into()));
        }
        Ref::filter_map(b, |o| o.as_ref().and_then(|v| v.downcast_ref::<T>()))
            .map_err(|_| ResourceError::WrongType(name.into()))
    }

    /// Exclusive access to a stored value.
    pub fn get_mut<T: Any>(&self, name: &str) -> Result<RefMut<'_, T>, ResourceError> {
        let b = self
            .slot(name)?
            .try_borrow_mut()
            .map_err(|_| ResourceError::Borrowed(name.into()))?;
        if b.is_none() {
            return Err(ResourceError::Empty(name.into()));
        }
        RefMut::filter_map(b, |o| o.as_mut().and_then(|v| v.downcast_mut::<T>()))
            .map_err(|_| ResourceError::WrongType(name.into()))
    }

    /// Stores a value, replacing the previous one.
    pub fn set<T: Any + Send>(&self, name: &str, value: T) -> Result<(), ResourceError> {
        let mut b = self
            .slot(name)?
            .try_borrow_mut()
            .map_err(|_| ResourceError::Borrowed(name.into()))?;
        *b = Some(Box::new(value));
        Ok(())
    }
}

/// Run-long f64 totals (energy absorbed, mass emitted, ...), accumulated in f64 as the
/// project's conventions ask. Keys are free-form; units belong in the key, e.g.
/// `"energy_absorbed_J"`.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Ledger {
    totals: BTreeMap<String, f64>,
}

impl Ledger {
    /// Adds to a total (creating it at zero).
    pub fn add(&mut self, key: &str, amount: f64) {
        *self.totals.entry(key.to_string()).or_insert(0.0) += amount;
    }
    /// A total (zero if never added to).
    pub fn get(&self, key: &str) -> f64 {
        self.totals.get(key).copied().unwrap_or(0.0)
    }
    /// All totals in key order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, f64)> {
        self.totals.iter().map(|(k, v)| (k.as_str(), *v))
    }
}
