//! `sapa_poison(path, budget [, selector [, seed]])`: the whole attack as a table function.
//!
//! It runs the filter itself (`crate::pipeline::run`, the same code as the CLI) into a temporary
//! Parquet file or shard directory when the query is planned, then serves that as a listing
//! table, so `COPY (SELECT * FROM sapa_poison('in.parquet', 0.1)) TO 'out.parquet'` streams the
//! poisoned rows with bounded memory. The temporary outputs live as long as the function's
//! registration (the session).

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use datafusion::catalog::{TableFunctionArgs, TableFunctionImpl, TableProvider};
use datafusion::common::{Result as DfResult, ScalarValue, plan_err};
use datafusion::datasource::file_format::parquet::ParquetFormat;
use datafusion::datasource::listing::{
    ListingOptions, ListingTable, ListingTableConfig, ListingTableUrl,
};
use datafusion::logical_expr::Expr;

use super::{SqlOptions, df_error};
use crate::bundle::LoadedBundle;
use crate::io::reader::list_shards;
use crate::pipeline::{self, AttackSettings, FilterOptions};
use crate::selection::SelectorKind;

#[derive(Debug)]
pub struct PoisonFunction {
    bundle: LoadedBundle,
    options: SqlOptions,
    outputs: Mutex<Vec<tempfile::TempDir>>,
}

impl PoisonFunction {
    pub fn new(bundle: LoadedBundle, options: SqlOptions) -> Self {
        PoisonFunction { bundle, options, outputs: Mutex::new(Vec::new()) }
    }
}

fn literal(expr: &Expr) -> Option<&ScalarValue> {
    match expr {
        Expr::Literal(value, _) => Some(value),
        _ => None,
    }
}

pub(crate) fn string_arg(expr: &Expr, what: &str) -> DfResult<String> {
    match literal(expr) {
        Some(ScalarValue::Utf8(Some(s)))
        | Some(ScalarValue::LargeUtf8(Some(s)))
        | Some(ScalarValue::Utf8View(Some(s))) => Ok(s.clone()),
        _ => plan_err!("sapa_poison: {what} must be a string literal, got {expr}"),
    }
}

pub(crate) fn number_arg(expr: &Expr, what: &str) -> DfResult<f64> {
    let value = literal(expr).and_then(|v| v.cast_to(&arrow::datatypes::DataType::Float64).ok());
    match value {
        Some(ScalarValue::Float64(Some(v))) => Ok(v),
        _ => plan_err!("sapa_poison: {what} must be a numeric literal, got {expr}"),
    }
}

impl TableFunctionImpl for PoisonFunction {
    fn call_with_args(&self, args: TableFunctionArgs) -> DfResult<Arc<dyn TableProvider>> {
        let exprs = args.exprs();
        if !(2..=4).contains(&exprs.len()) {
            return plan_err!(
                "sapa_poison(path, budget [, selector [, seed]]) takes 2 to 4 arguments, got {}",
                exprs.len()
            );
        }
        let input = PathBuf::from(string_arg(&exprs[0], "path")?);
        let budget = number_arg(&exprs[1], "budget")?;
        let selector = match exprs.get(2) {
            Some(e) => {
                let name = string_arg(e, "selector")?;
                match <SelectorKind as clap::ValueEnum>::from_str(&name, true) {
                    Ok(kind) => kind,
                    Err(_) => return plan_err!("sapa_poison: unknown selector '{name}'"),
                }
            }
            None => self.options.attack.selector,
        };
        let session = &self.options.attack;
        let seed = match exprs.get(3) {
            Some(e) => number_arg(e, "seed")? as u64,
            None => session.seed,
        };
        let dir = tempfile::Builder::new()
            .prefix("sapa-sql-")
            .tempdir()
            .map_err(|e| df_error(crate::Error::io(&input, e)))?;
        let single = input.is_file();
        let output = dir.path().join(if single { "poisoned.parquet" } else { "poisoned" });
        let attack = AttackSettings {
            selector,
            seed,
            // The session's sequence where the selector ranks one (sapa, tss).
            score: if matches!(selector, SelectorKind::Sapa | SelectorKind::Tss) {
                session.score
            } else {
                Default::default()
            },
            ..session.clone()
        };
        let options = FilterOptions {
            input: input.clone(),
            output: output.clone(),
            models: self.bundle.dir.clone(),
            attack,
            budget,
            roles: self.options.roles.clone(),
            threads: self.options.threads,
            ..FilterOptions::default()
        };
        pipeline::run(&options).map_err(df_error)?;
        let first = list_shards(&output, &self.options.roles).map_err(df_error)?.remove(0);
        let schema = crate::io::reader::ShardReader::open(&first.path, 1).map_err(df_error)?.schema;
        let location =
            if single { output.display().to_string() } else { format!("{}/", output.display()) };
        let url = ListingTableUrl::parse(&location)?;
        let listing =
            ListingOptions::new(Arc::new(ParquetFormat::default())).with_file_extension(".parquet");
        let config = ListingTableConfig::new(url).with_listing_options(listing).with_schema(schema);
        let table = ListingTable::try_new(config)?;
        self.outputs.lock().unwrap().push(dir);
        Ok(Arc::new(table))
    }
}
