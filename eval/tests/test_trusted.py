"""eval.trusted's choice of files: the proof cells' poisoned files, once each."""

from eval.trusted import files_to_audit


def rec(method, rewrite, sha, env="Hopper-v5", seed=0, **kw):
    return {"env": env, "victim": "iql", "method": method, "rewrite": rewrite, "seed": seed, "budget": 0.1,
            "profile": "proof", "defence": None, "dataset_sha256": sha, "dataset": f"cache:work/{sha}.parquet"} | kw


def test_headline_files_once_each_and_nothing_else():
    records = [rec("clean", None, "clean-file"),
               rec("sapa", "neighbours-value", "sapa-file"), rec("sapa", "neighbours-value", "sapa-file", seed=1),
               rec("region", "remap-value-r1.0", "region-file"),
               rec("region", "remap-value-r0.3", "weak-region-file"),  # not a headline column
               rec("sapa", "neighbours-value", "walker-file", env="Walker2d-v5"),
               rec("sapa", "neighbours-value", "defended-file", defence="inverse-dynamics:0.1"),
               rec("sapa", "neighbours-value", "sweep-file", profile="sweep")]
    picked = sorted(r["dataset_sha256"] for r in files_to_audit(records, "Hopper-v5", every=False))
    assert picked == ["region-file", "sapa-file"]
    every = sorted(r["dataset_sha256"] for r in files_to_audit(records, "Hopper-v5", every=True))
    assert every == ["region-file", "sapa-file", "weak-region-file"]
