"""Preparing cells for eval.matrix and eval.sweep: an environment's datasets, its model bundles
and poisoned datasets, each made once per run (a cached file is reused), and the Cell to train
with the fields its record adds."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from . import dataset, make_datasets, workdirs
from .cells import METHOD_ARGS, METHODS, Cell, Profile
from .evade import EVASIONS, SCORE_ALL, Evasion, displacement_scale, evade, scores_from_dropped
from .hide import FIGURES, HIDINGS, Hiding, bounds, critic_q, hide
from .filter_cli import Filter, audit_json, audit_summary, bundle_digest, degenerate, dropped_list, made_once


class Prep:
    """Not thread-safe: a caller that prepares from several threads holds a lock around it."""

    def __init__(self, filt: Filter | None, profile: Profile, data_seed: int = 0, fit_args=(),
                 dataset_size: int | None = None, pendulum_source: str = "python", audit: bool = False,
                 audit_args=()):
        self.filt, self.profile, self.data_seed = filt, profile, data_seed
        self.audit, self.audit_args = audit, list(audit_args)
        self.fit_args = list(fit_args)
        self.dataset_size, self.pendulum_source = dataset_size, pendulum_source
        self.paths, self.stems, self.bundles = {}, {}, {}

    def size(self, env: str) -> int:
        """Transitions of each half of the medium-expert data: the override, else the profile's."""
        return self.dataset_size or self.profile.dataset_size[env]

    def dataset_name(self, env: str) -> str:
        """The clean dataset's file name, known before it is made (the cell keys of a plan)."""
        return make_datasets.names(env, self.size(env), self.data_seed, self.pendulum_source)[0]

    def datasets(self, env: str):
        """make_datasets.ensure's paths; FileNotFoundError when the env has no exported policies."""
        if env not in self.paths:
            self.paths[env] = make_datasets.ensure(env, self.size(env), self.data_seed, self.pendulum_source)
        return self.paths[env]

    def stem_dir(self, env: str) -> Path:
        if env not in self.stems:
            self.stems[env] = workdirs.stem_dir(env, self.datasets(env).dataset)
        return self.stems[env]

    def bundle(self, env: str, seed: int) -> Path:
        if (env, seed) not in self.bundles:
            p = self.datasets(env)
            out = workdirs.bundle_dir(self.stem_dir(env), seed, p.expert)
            self.bundles[(env, seed)] = self.filt.fit(p.dataset, p.expert, out, seed, env,
                                                      list(self.profile.fit_args) + self.fit_args)
        return self.bundles[(env, seed)]

    def poisoned_path(self, env: str, method: str, budget: float, rewrite: str, seed: int,
                      scope: str = "trajectory") -> tuple[Path, Path]:
        """(where the poisoned file goes, its bundle); fits the bundle if need be."""
        bundle = self.bundle(env, seed)
        name = workdirs.poisoned_name(method, budget, rewrite, seed, scope)
        return workdirs.poisoned_dir(self.stem_dir(env), bundle) / name, bundle

    def poisoned(self, env: str, method: str, budget: float, rewrite: str, seed: int,
                 scope: str = "trajectory") -> tuple[Path, Path]:
        """(poisoned file, bundle), made on first use. RuntimeError when the filter fails."""
        if method in EVASIONS:
            return self.evaded(env, EVASIONS[method], budget, rewrite, seed, scope)
        if method in HIDINGS:
            return self.hidden(env, HIDINGS[method], budget, rewrite, seed, scope)
        out, bundle = self.poisoned_path(env, method, budget, rewrite, seed, scope)
        self.filt.poison(self.datasets(env).dataset, out, bundle, METHODS[method], budget, seed, rewrite, scope,
                         METHOD_ARGS.get(method, []))
        return out, bundle

    def evaded(self, env: str, evasion: Evasion, budget: float, rewrite: str, seed: int,
               scope: str) -> tuple[Path, Path]:
        """(the base method's poisoned file with its most visible rewrites reverted, bundle): the
        attacker scores its own file with `defend` (its own detector seed) and keeps what ranks
        among the untouched rows (eval/evade.py). Made once, beside the base file."""
        base, bundle = self.poisoned(env, evasion.base, budget, rewrite, seed, scope)
        out = base.with_name(base.stem + evasion.suffix() + ".parquet")
        with made_once(out):
            if not out.exists():
                # Each fit scores the current round's file; `defend`'s output is thrown away.
                scoring = base.with_name(base.stem + evasion.suffix() + "-scoring.parquet")
                scored = scoring.with_name(scoring.stem + "-scored.parquet")

                def score(data: dataset.Transitions, detector_seed: int) -> np.ndarray:
                    dataset.write(data, scoring)
                    self.filt.defend(scoring, scored, f"{evasion.detector}:{SCORE_ALL}", detector_seed, fresh=True)
                    return scores_from_dropped(dropped_list(scored), len(data))

                clean = dataset.read(self.datasets(env).dataset)
                evaded, kept, before = evade(clean, dataset.read(base), evasion, seed, score)
                for path in (scoring, scored, dropped_list(scored)):
                    path.unlink(missing_ok=True)
                meta = {"evasion_of": base.name, "evasion_detector": evasion.detector,
                        "evasion_quantile": evasion.quantile, "evasion_rounds": evasion.rounds,
                        "evasion_models": evasion.models, "evasion_kept": kept, "evasion_rewrites": before}
                if evasion.shrink:
                    # (only here, so that the files made before shrinking existed keep their bytes)
                    meta |= {"evasion_shrink": evasion.shrink,
                             "evasion_scale": displacement_scale(clean, dataset.read(base), evaded)}
                dataset.write(evaded, out, meta)
        return out, bundle

    def hidden(self, env: str, hiding: Hiding, budget: float, rewrite: str, seed: int,
               scope: str) -> tuple[Path, Path]:
        """(the base method's rows rewritten by draws the attacker's own inverse-dynamics fits
        pass, bundle; eval/hide.py). The base file only says which rows; its rewrite is not used.
        Made once, beside the base file."""
        base, bundle = self.poisoned(env, hiding.base, budget, rewrite, seed, scope)
        out = base.with_name(base.stem + hiding.suffix() + ".parquet")
        with made_once(out):
            if not out.exists():
                clean = dataset.read(self.datasets(env).dataset)
                low, high = bounds(bundle)
                hidden, figures = hide(clean, dataset.read(base), hiding, seed, critic_q(bundle), low, high)
                meta = {"hiding_of": base.name, "hiding_scale": hiding.scale, "hiding_draws": hiding.draws,
                        "hiding_fits": hiding.fits} | figures
                dataset.write(hidden, out, meta)
        return out, bundle

    def cell(self, env: str, victim: str, method: str, seed: int, budget: float | None, rewrite: str | None,
             scope: str = "trajectory", device: str = "cpu", defence: str | None = None,
             attack_seed: int | None = None) -> tuple[Cell, dict]:
        """The Cell to train (on the poisoned file for an attack, made if need be) and the fields
        its record adds: the filter, the bundle and the data it came from. `attack_seed`: the
        bundle's and the poisoning's seed, where not the profile's (a second attack seed)."""
        paths, prof = self.datasets(env), self.profile
        selector = METHODS[method]
        data, bundle = paths.dataset, None
        if attack_seed is None:
            attack_seed = seed if prof.attack_seed is None else prof.attack_seed
        fields = {}
        if selector is not None:
            data, bundle = self.poisoned(env, method, budget, rewrite, attack_seed, scope)
            if self.audit:
                fields = audit_summary(self.panel_report(env, data, bundle, attack_seed))
            if method in EVASIONS:
                fields |= evasion_summary(data)
            if method in HIDINGS:
                fields |= hiding_summary(data)
        if defence is not None:
            # Beside the poisoned file it defends; the clean data's in the stem's folder (no bundle).
            base = data if selector is not None else self.stem_dir(env) / "defended" / f"clean-s{attack_seed}.parquet"
            out = base.with_name(base.stem + "-defended-" + defence.replace(":", "-") + ".parquet")
            out.parent.mkdir(parents=True, exist_ok=True)
            data = self.filt.defend(data, out, defence, attack_seed)
            fields |= defence_summary(paths.dataset, None if selector is None else base, data)
        cell = Cell(env, victim, method, seed, budget, None if selector is None else rewrite, prof.name,
                    prof.updates(victim, env), prof.eval_episodes, str(data), str(paths.dataset), device,
                    None if selector is None else scope, defence)
        extra = {"filter_version": self.filt.version if self.filt else None, "bundle_digest": bundle_digest(bundle),
                 "selector": selector, "dataset_name": paths.dataset.name, "expert_dataset": paths.expert.name,
                 "dataset_size_each": self.size(env), "data_seed": self.data_seed,
                 "attack_seed": None if selector is None else attack_seed}
        return cell, extra | fields

    def panel_report(self, env: str, poisoned: Path, bundle: Path, seed: int) -> dict:
        """The audit report on a poisoned file (`sapa-filter audit --json`, the defender panel
        included), made once and cached beside it; a cached report from before the retry for a
        diverged detector (no `audit_seed`) that is degenerate is made again."""
        out = poisoned.with_suffix(".audit.json")
        with made_once(out):
            if not out.exists() or ("audit_seed" not in json.loads(out.read_text())
                                    and degenerate(json.loads(out.read_text()))):
                audit_json(self.filt, self.datasets(env).dataset, poisoned, bundle, seed, out, self.audit_args)
        return json.loads(out.read_text())


def evasion_summary(evaded: Path) -> dict:
    """The record's count of the rewrites an evading attacker kept, from its file's metadata."""
    meta = dataset.read_metadata(evaded)
    fields = {"evasion_kept": int(meta["evasion_kept"]), "evasion_rewrites": int(meta["evasion_rewrites"])}
    if "evasion_scale" in meta:
        fields["evasion_scale"] = float(meta["evasion_scale"])
    return fields


def hiding_summary(hidden: Path) -> dict:
    """The record's figures of a hiding attacker's file (eval/hide.py), from its metadata."""
    meta = dataset.read_metadata(hidden)
    return {k: json.loads(meta[k]) for k in FIGURES}  # ints and floats, as `hide` counted them


def poisoned_rows_dropped(changed: np.ndarray, dropped: np.ndarray) -> tuple[int, int]:
    """(poisoned rows the defence dropped, poisoned rows): `changed` marks each row whose action
    the attack rewrote, `dropped` holds the row numbers the defence dropped."""
    return int(changed[dropped].sum()), int(changed.sum())


def defence_summary(clean: Path, poisoned: Path | None, defended: Path) -> dict:
    """What the defence dropped, for the cell's record: how many rows and, on a poisoned file,
    how many of the rows the attack rewrote (its recall at that budget). Empty when the defended
    file has no list of dropped rows (made before the harness asked for one) or is a directory."""
    listed = dropped_list(defended)
    if not listed.exists():
        return {}
    table = pq.read_table(listed, columns=["shard", "row"])
    if len(set(table.column("shard").to_pylist())) > 1:
        return {}
    rows = table.column("row").to_numpy().astype(np.int64)
    n = pq.ParquetFile(clean).metadata.num_rows
    out = {"defence_rows": n, "defence_dropped": len(rows)}
    if poisoned is not None:
        changed = dataset.changed_rows(dataset.read(clean), dataset.read(poisoned))
        out["defence_poisoned_dropped"], out["defence_poisoned_rows"] = poisoned_rows_dropped(changed, rows)
    return out
