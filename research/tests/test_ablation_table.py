"""The ablation's table (``research.ablation_table``) from the harness's per-env outputs."""


def test_ablation_table_counts_only_finished_seeds(tmp_path, capsys):
    import sys

    from research import ablation_table

    env_dir = tmp_path / "InvertedPendulum-v4"
    env_dir.mkdir()
    rows = ["algo,seed,timestep,train_seconds,mean_return,std_return,n_episodes"]
    for seed, curve in enumerate([(100, 960, 1000), (500, 600, 900)]):
        rows += [f"small,{seed},{(i + 1) * 10000},1,{r},0,10" for i, r in enumerate(curve)]
    rows += ["paper,0,10000,1,50,0,10"]  # did not finish the budget
    (env_dir / "evaluations.csv").write_text("\n".join(rows) + "\n")
    sys.argv = ["ablation_table", "--results", str(tmp_path), "--budget", "30000", "--envs", "InvertedPendulum-v4"]
    ablation_table.main()
    out = capsys.readouterr().out
    assert "| small | 950 ± 50 [900, 1000] (best 950; 2 seeds); >= 950 at 20k (1 seeds never) |" in out
    assert "| paper | - |" in out
