//! `sapa_poison(path, budget [, selector [, seed]])` on the cluster.
//!
//! The local `sapa_poison` runs the whole filter inside the planning process and serves its
//! temporary output: on a cluster that would do all the work on the client and point the
//! executors at a file only the client has. Here it is a view over the plain-SQL attack
//! (docs/sql.md): score, phi within each trajectory (`PARTITION BY` the episode column, so a
//! trajectory never spans partitions), each trajectory's share of the budget, ties by
//! `sapa_tie`, and `sapa_rewrite` for the chosen rows. Order is the filter's: the input is read
//! through [`PositionedParquet`], so a step is its row's place within the trajectory in file
//! order and the budget is carried over trajectories in the order their first rows come in the
//! files, whatever the episode ids. The view's plan travels to the scheduler and the
//! per-trajectory work runs on the executors; the result equals the CLI's actions for the same
//! input, bundle, budget and seed, on any file order (tests/it/cluster.rs). It needs the
//! episode-id column (data delimited by end markers only runs locally) and ranks by sapa or tss.

use std::path::PathBuf;
use std::sync::Arc;

use datafusion::catalog::{TableFunctionArgs, TableFunctionImpl, TableProvider};
use datafusion::common::{Result as DfResult, plan_err};
use datafusion::datasource::ViewTable;
use datafusion::prelude::SessionContext;

use super::Catalog;
use super::positioned::{POSITION_COLUMN, PositionedParquet};
use crate::selection::{self, ScoreSequence};
use crate::sql::poison::{number_arg, string_arg};
use crate::sql::{SqlOptions, register_functions};

#[derive(Debug)]
pub struct ClusterPoison {
    catalog: Arc<Catalog>,
    options: SqlOptions,
}

impl ClusterPoison {
    pub fn new(catalog: Arc<Catalog>, options: SqlOptions) -> Self {
        ClusterPoison { catalog, options }
    }
}

fn quoted(name: &str) -> String {
    format!("\"{}\"", name.replace('"', "\"\""))
}

/// The plain-SQL attack over table `input` with `columns` (in order) and [`POSITION_COLUMN`], as
/// one query. A step is its row's rank within the trajectory by position; the budget's shares
/// are carried over the trajectories ordered by their first row's position (the filter's
/// `floor(eps * N)` rule). The tie-break key is a column of `scored`, not an expression in the
/// ranking's ORDER BY: Ballista ships the sort keys of its own shuffles without our codec
/// (`Catalog::registry`).
pub fn attack_sql(columns: &[String], options: &SqlOptions, selector: &str, budget: f64) -> String {
    let roles = &options.roles;
    let (obs, act, episode, position) = (
        quoted(&roles.observations),
        quoted(&roles.actions),
        quoted(&roles.episode),
        quoted(POSITION_COLUMN),
    );
    let window = if selector == "tss" { "sapa_tss" } else { "sapa_shapley" };
    let score = match options.attack.score {
        ScoreSequence::Scorer => format!("sapa_score({obs}, {act})"),
        ScoreSequence::Advantage => format!("sapa_score({obs}, {act}, 'advantage')"),
    };
    // The filter's rule (`selection::BudgetCarry`), over the rows up to and including each
    // trajectory in the order its first row comes in the input.
    let share =
        selection::budget_share_sql(budget, "SUM(sapa_len) OVER (ORDER BY sapa_first)", "sapa_len");
    let output: Vec<String> = columns
        .iter()
        .map(|c| if *c == roles.actions { format!("CASE WHEN sapa_r <= sapa_share THEN sapa_rewrite({obs}, {episode}, sapa_step) ELSE {act} END AS {act}") } else { quoted(c) })
        .collect();
    format!(
        "WITH stepped AS (SELECT *, ROW_NUMBER() OVER (PARTITION BY {episode} ORDER BY {position}) - 1 AS sapa_step FROM input), \
         scored AS (SELECT *, {window}({score}) OVER (PARTITION BY {episode} ORDER BY sapa_step) AS sapa_phi, sapa_tie({episode}, sapa_step) AS sapa_tie_key FROM stepped), \
         episodes AS (SELECT {episode} AS sapa_e, COUNT(*) AS sapa_len, MIN({position}) AS sapa_first FROM input GROUP BY {episode}), \
         shares AS (SELECT sapa_e, {share} AS sapa_share FROM episodes), \
         ranked AS (SELECT scored.*, sapa_share, ROW_NUMBER() OVER (PARTITION BY scored.{episode} ORDER BY sapa_phi DESC, sapa_tie_key DESC, sapa_step) AS sapa_r \
                    FROM scored JOIN shares ON scored.{episode} = shares.sapa_e) \
         SELECT {} FROM ranked ORDER BY {position}",
        output.join(", ")
    )
}

impl TableFunctionImpl for ClusterPoison {
    fn call_with_args(&self, args: TableFunctionArgs) -> DfResult<Arc<dyn TableProvider>> {
        let exprs = args.exprs();
        if !(2..=4).contains(&exprs.len()) {
            return plan_err!(
                "sapa_poison(path, budget [, selector [, seed]]) takes 2 to 4 arguments, got {}",
                exprs.len()
            );
        }
        let path = std::path::absolute(PathBuf::from(string_arg(&exprs[0], "path")?))?;
        let budget = number_arg(&exprs[1], "budget")?;
        if !(0.0..=1.0).contains(&budget) {
            return plan_err!("sapa_poison: budget must be within [0, 1], got {budget}");
        }
        let selector = match exprs.get(2) {
            Some(e) => string_arg(e, "selector")?.to_ascii_lowercase(),
            None => self.options.attack.selector.name().to_string(),
        };
        if selector != "sapa" && selector != "tss" {
            return plan_err!(
                "sapa_poison on the cluster ranks by 'sapa' or 'tss', got '{selector}'; other selectors run with --engine datafusion"
            );
        }
        let mut options = self.options.clone();
        if let Some(e) = exprs.get(3) {
            options.attack.seed = number_arg(e, "seed")? as u64;
        }
        let functions = self
            .catalog
            .functions(&self.catalog.key_for(&options))
            .map_err(crate::sql::df_error)?;
        // The plan is built in a plain local session (our functions, the input as a positioned
        // table); only the plan leaves this process. Table functions are called synchronously
        // while the statement is planned, inside the client's multi-threaded runtime.
        let local = SessionContext::new();
        register_functions(&local, &functions);
        let input = PositionedParquet::open(&path, &options.roles)?;
        let columns: Vec<String> = input
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .filter(|n| n != POSITION_COLUMN)
            .collect();
        for needed in [&options.roles.observations, &options.roles.actions, &options.roles.episode]
        {
            if !columns.contains(needed) {
                return plan_err!(
                    "sapa_poison on the cluster needs column '{needed}' in {} (trajectories delimited by end markers only, without an episode id, run with --engine datafusion)",
                    path.display()
                );
            }
        }
        local.register_table("input", Arc::new(input))?;
        let sql = attack_sql(&columns, &options, &selector, budget);
        let handle = tokio::runtime::Handle::current();
        let plan = tokio::task::block_in_place(|| {
            handle.block_on(async {
                Ok::<_, datafusion::error::DataFusionError>(
                    local.sql(&sql).await?.into_unoptimized_plan(),
                )
            })
        })?;
        Ok(Arc::new(ViewTable::new(plan, None)))
    }
}
