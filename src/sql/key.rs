//! What makes one set of SAPA functions: the bundle (by digest) and the session's settings.
//!
//! On a Ballista cluster a function travels as its name plus this key, written as JSON into the
//! plan (`fun_definition`, see `crate::cluster::codec`). The scheduler and each executor rebuild
//! the functions from it over their own copy of the bundle, so the client's `--seed`, `--window`
//! and rewrite settings reach every process, and a process whose bundle differs is caught by the
//! digests before it computes anything.

use serde::{Deserialize, Serialize};

use super::SqlOptions;
use crate::bundle::LoadedBundle;
use crate::pipeline::AttackSettings;

/// Bumped when the meaning of a field changes, so that mixed versions refuse each other.
pub const KEY_VERSION: u32 = 2;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FunctionKey {
    pub v: u32,
    /// `bundle.json`'s `digest`: the model files.
    pub digest: String,
    /// SHA-256 of the `bundle.json` bytes: also the statistics the functions use.
    pub manifest: String,
    /// The session's attack settings, the same type the filter holds (floats as bits).
    pub attack: AttackSettings,
}

impl FunctionKey {
    pub fn new(bundle: &LoadedBundle, manifest_sha: &str, options: &SqlOptions) -> Self {
        FunctionKey {
            v: KEY_VERSION,
            digest: bundle.manifest.digest.clone(),
            manifest: manifest_sha.to_string(),
            attack: options.attack.clone(),
        }
    }

    /// The session settings this key stands for (threads and column roles are per process).
    pub fn apply_to(&self, options: SqlOptions) -> SqlOptions {
        SqlOptions { attack: self.attack.clone(), ..options }
    }

    pub fn to_blob(&self) -> Vec<u8> {
        serde_json::to_vec(self).expect("a function key serialises")
    }

    pub fn from_blob(blob: &[u8]) -> std::result::Result<Self, String> {
        serde_json::from_slice(blob).map_err(|e| format!("not a sapa-filter function key ({e}); is every process the same sapa-filter version?"))
    }

    /// The bundle part, as messages show it.
    pub fn bundle_label(&self) -> String {
        format!("digest {}, manifest {}", short(&self.digest), short(&self.manifest))
    }
}

fn short(hex: &str) -> &str {
    &hex[..hex.len().min(12)]
}

/// SHA-256 of the bundle's `bundle.json`.
pub fn manifest_sha(bundle: &LoadedBundle) -> crate::Result<String> {
    crate::bundle::sha256_file(&bundle.path_of(crate::bundle::MANIFEST_FILE))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rewrite::{Objective, Propose};

    #[test]
    fn a_key_round_trips_through_its_blob_and_restores_the_options() {
        let attack = AttackSettings {
            seed: 7,
            half_width: 3,
            candidates: Some(5),
            propose: Some(Propose::Neighbours),
            objective: Objective::Score,
            value_quantile: 0.05,
            corruption_range: 0.3,
            ..AttackSettings::default()
        };
        let options = SqlOptions { attack: attack.clone(), ..SqlOptions::default() };
        let bundle = LoadedBundle {
            dir: "b".into(),
            manifest: serde_json::from_str(include_str!("../../models/pendulum/bundle.json"))
                .unwrap(),
        };
        let key = FunctionKey::new(&bundle, "abc", &options);
        let back = FunctionKey::from_blob(&key.to_blob()).unwrap();
        assert_eq!(back, key);
        let restored = back.apply_to(SqlOptions { threads: 3, ..SqlOptions::default() });
        assert_eq!(restored.attack, attack);
        assert_eq!(restored.threads, 3, "threads are the process's own");
        assert!(FunctionKey::from_blob(b"sapa_score").is_err());
    }
}
