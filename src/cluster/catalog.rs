//! One process's bundle and the function sets built from it, one per [`FunctionKey`] a plan
//! asked for.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use arrow::datatypes::{DataType, Field};
use ballista_core::registry::BallistaFunctionRegistry;
use datafusion::common::{Result as DfResult, plan_err};
use datafusion::logical_expr::{ScalarUDF, WindowUDF};

use super::TAG;
use super::refused::{DelayedUdf, RefusedUdf, RefusedUdwf};
use crate::bundle::LoadedBundle;
use crate::error::Result;
use crate::sql::{FunctionKey, Functions, SqlOptions, build_functions, key};

/// Which part a process plays: it decides how a refused key is reported.
#[derive(Clone, Debug)]
pub enum Role {
    Client,
    Scheduler,
    /// Its id and the address it is reached at, for messages.
    Executor {
        id: String,
        addr: String,
    },
}

impl Role {
    fn describe(&self) -> String {
        match self {
            Role::Client => "the client".into(),
            Role::Scheduler => "the scheduler".into(),
            Role::Executor { id, addr } => format!("executor {id} ({addr})"),
        }
    }
}

pub struct Catalog {
    pub bundle: LoadedBundle,
    manifest: String,
    /// This process's own key (its bundle with the base settings): what every decoded key is
    /// checked against.
    own: FunctionKey,
    role: Role,
    /// Model threads and column roles: per process, not part of a key.
    base: SqlOptions,
    /// Built function sets by key blob: the models are opened once per key and process.
    sets: Mutex<HashMap<Vec<u8>, Arc<Functions>>>,
    /// Test hook (`cluster executor --test-delay-ms`): `sapa_score` announces itself and waits.
    test_delay: Option<Duration>,
}

impl std::fmt::Debug for Catalog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Catalog")
            .field("bundle", &self.bundle.dir)
            .field("role", &self.role)
            .finish()
    }
}

impl Catalog {
    pub fn load(
        models: &Path,
        role: Role,
        base: SqlOptions,
        test_delay: Option<Duration>,
    ) -> Result<Self> {
        let bundle = crate::bundle::load(models)?;
        let manifest = key::manifest_sha(&bundle)?;
        let own = FunctionKey::new(&bundle, &manifest, &base);
        Ok(Catalog {
            bundle,
            manifest,
            own,
            role,
            base,
            sets: Mutex::new(HashMap::new()),
            test_delay,
        })
    }

    /// The key of this process's bundle with the settings of `options`.
    pub fn key_for(&self, options: &SqlOptions) -> FunctionKey {
        FunctionKey::new(&self.bundle, &self.manifest, options)
    }

    /// The function set of `key`, built on first use.
    pub fn functions(&self, key: &FunctionKey) -> Result<Arc<Functions>> {
        let blob = key.to_blob();
        if let Some(set) = self.sets.lock().unwrap().get(&blob) {
            return Ok(set.clone());
        }
        let options = key.apply_to(self.base.clone());
        let set = Arc::new(build_functions(&self.bundle, &options, Arc::new(key.clone()))?);
        self.sets.lock().unwrap().insert(blob, set.clone());
        Ok(set)
    }

    /// Why this process cannot run functions of `key`, if it cannot.
    fn mismatch(&self, key: &FunctionKey) -> Option<String> {
        let mine = &self.own;
        if key.v != mine.v {
            return Some(format!(
                "{TAG} {} runs function key version {} but the query was planned with version {}; every process must run the same sapa-filter",
                self.role.describe(),
                mine.v,
                key.v
            ));
        }
        (key.digest != mine.digest || key.manifest != mine.manifest).then(|| {
            format!(
                "{TAG} {} loaded bundle {} ({}) but the query was planned with {}; every process must load the same bundle",
                self.role.describe(),
                self.bundle.dir.display(),
                mine.bundle_label(),
                key.bundle_label()
            )
        })
    }

    fn key_of(&self, name: &str, blob: &[u8]) -> DfResult<FunctionKey> {
        if blob.is_empty() {
            // Arrived by name only (not through our codec): never fall back to a default.
            return plan_err!(
                "{TAG} {name} reached {} without its bundle key; the plan was not encoded by sapa-filter",
                self.role.describe()
            );
        }
        FunctionKey::from_blob(blob).or_else(|e| plan_err!("{TAG} {name}: {e}"))
    }

    /// A scalar function of a plan: `name` rebuilt from its key `blob`.
    pub fn resolve_udf(&self, name: &str, blob: &[u8]) -> DfResult<Arc<ScalarUDF>> {
        let key = self.key_of(name, blob)?;
        if let Some(message) = self.mismatch(&key) {
            return match self.role {
                // An executor's decoding error loses its text on the way to the client; a
                // function that fails when run carries it whole (docs/cluster-design.md, 5).
                Role::Executor { .. } => Ok(Arc::new(ScalarUDF::from(RefusedUdf::new(
                    name,
                    message,
                    self.return_type_of(name),
                )))),
                _ => plan_err!("{message}"),
            };
        }
        let set = self.functions(&key).map_err(crate::sql::df_error)?;
        let Some(udf) = set.scalar(name) else {
            return plan_err!("{TAG} no SAPA scalar function named {name}");
        };
        match (&self.role, self.test_delay) {
            (Role::Executor { id, .. }, Some(delay)) if name == "sapa_score" => {
                Ok(Arc::new(ScalarUDF::from(DelayedUdf::new(udf.clone(), id.clone(), delay))))
            }
            _ => Ok(Arc::new(udf.clone())),
        }
    }

    /// What the SAPA scalar function `name` returns (for this bundle's action dimension).
    fn return_type_of(&self, name: &str) -> DataType {
        match name {
            "sapa_tie" => DataType::UInt64,
            "sapa_rewrite" => DataType::FixedSizeList(
                Arc::new(Field::new("item", DataType::Float32, true)),
                self.bundle.manifest.act_dim as i32,
            ),
            _ => DataType::Float32,
        }
    }

    /// The function registry of an executor: DataFusion's functions as Ballista has them, plus a
    /// stand-in under each SAPA name for what arrives by name only. Ballista serialises the
    /// expressions inside its own plan nodes (range and sort shuffles, their sort keys) with a
    /// codec of its own, which writes no key; such an expression resolves here and, if it is
    /// evaluated, fails with what to do instead (an error while decoding would lose its text).
    pub fn registry(&self) -> BallistaFunctionRegistry {
        let mut registry = BallistaFunctionRegistry::default();
        let message = |name: &str| {
            format!(
                "{TAG} {name} reached {} by name, without its bundle key: Ballista serialised it inside one of its own plan nodes (a shuffle or its sort keys); compute it as a column first, e.g. SELECT ..., {name}(...) AS v ... ORDER BY v",
                self.role.describe()
            )
        };
        for name in ["sapa_score", "sapa_rewrite", "sapa_tie"] {
            registry.scalar_functions.insert(
                name.into(),
                Arc::new(ScalarUDF::from(RefusedUdf::new(
                    name,
                    message(name),
                    self.return_type_of(name),
                ))),
            );
        }
        for name in ["sapa_shapley", "sapa_tss"] {
            registry.window_functions.insert(
                name.into(),
                Arc::new(WindowUDF::from(RefusedUdwf::new(name, message(name)))),
            );
        }
        registry
    }

    /// A window function of a plan, likewise.
    pub fn resolve_udwf(&self, name: &str, blob: &[u8]) -> DfResult<Arc<WindowUDF>> {
        let key = self.key_of(name, blob)?;
        if let Some(message) = self.mismatch(&key) {
            return match self.role {
                Role::Executor { .. } => {
                    Ok(Arc::new(WindowUDF::from(RefusedUdwf::new(name, message))))
                }
                _ => plan_err!("{message}"),
            };
        }
        let set = self.functions(&key).map_err(crate::sql::df_error)?;
        match set.window(name) {
            Some(udwf) => Ok(Arc::new(udwf.clone())),
            None => plan_err!("{TAG} no SAPA window function named {name}"),
        }
    }
}
