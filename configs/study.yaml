# The data-efficiency study (benchmarks/study.py): every (task, arm, seed) is one job of `lerobot-dagger run`
# from the task's CPU preset, in the low-data regime (10 demos, then 4 rounds of 10 episodes), every checkpoint
# re-evaluated on the same 200 held-out seeds. 2 tasks x 14 arms x 3 seeds = 84 jobs.
output_dir: outputs/study
# finished jobs' records and the CSV, plots and table made from them, committed: the study accumulates across
# machines and sessions
results_dir: benchmarks/results/study
tasks:
  transfer_cube: configs/transfer_cube_cpu.yaml
  insertion: configs/insertion_cpu.yaml
seeds: [0, 1, 2]
overrides: ["--initial_demos=10"]
arms:
  - {name: bc, strategy: bc}
  # β mixed per executed chunk (the README's "β-DAgger's decline"), decaying over the rounds
  - {name: dagger, strategy: "dagger:beta=0.5,schedule=exponential,decay=0.5,block=10"}
  - {name: hg_dagger, strategy: hg_dagger}
  - {name: ensemble_dagger, strategy: ensemble_dagger}
  - {name: safe_dagger, strategy: safe_dagger}
  - {name: lazy_dagger, strategy: lazy_dagger}
  # LazyDAgger's classifier, fit out of sample, with HG-DAgger's release (README: "Which gates catch the learner's errors")
  - {name: lazy_dagger_release, strategy: "lazy_dagger:cross_fit.folds=2,min_takeover_steps=10,tau_auto=0.1,release_window=5"}
  - {name: thrifty_dagger, strategy: thrifty_dagger}
  - {name: lazy_dagger_query, strategy: "lazy_dagger_query:fraction=0.2"}
  # its control: as many states drawn uniformly (DADAgger's comparison)
  - {name: lazy_dagger_query_random, strategy: "lazy_dagger_query:fraction=0.2,selection=random"}
  # the same doubtful states, each stretch queried from where its doubt starts, not at its peak (README: "Where they land")
  - {name: lazy_dagger_query_onset, strategy: "lazy_dagger_query:fraction=0.2,selection=doubt_onset"}
  # its queries labelled until the round's policy agrees again (HG-DAgger's preset release: within 0.1 for 5 steps)
  - {name: lazy_dagger_query_release, strategy: "lazy_dagger_query:fraction=0.2,release_threshold=0.1,release_window=5"}
  # Warm-Stagger: the loop's round-0 demonstrations come first (`warm_stagger` names the same strategy, so no arm of its own)
  - {name: stagger, strategy: stagger}
  # CR-DAgger: its operator's bounded pushes on the executing round-0 policy, a residual head on it trained on them
  - {name: residual, strategy: "cr_dagger:window=2",
     overrides: ["--train.mode=residual", "--train.residual.type=act_residual"]}
reeval_episodes: 200
reeval_envs: 1
threads: 1
executor: local
# two jobs at once share the 2 cores of the development machine; raise it on a bigger one
parallel: 2
