# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A tour of coopcruise from Python
#
# A scenario, a run, its tables and figures, a small sweep, and a controller of your own
# beside the paper's. Open it with `jupytext --to notebook examples/tour.py`, or run it as
# a script: `.venv/bin/python examples/tour.py` from the repository's folder.

# %%
# %matplotlib inline
import coopcruise as cc

cc.presets()

# %% [markdown]
# ## A scenario and a run
# The paper's non-symmetric 4-vehicle case, with 150 ms of V2V delay and 40 ms of jitter.
# `simulate` runs every node in this process, in virtual time.

# %%
sc = cc.scenario("paper-emu-nonsymmetric", {"network.v2v.delay_ms": 150, "network.v2v.jitter_ms": 40,
                                            "duration_s": 20}, seed=3)
run = cc.simulate(sc)
m = run.metrics
print(f"synchronized: {m.synchronized}, agreement at {m.agreement_time_s} s, "
      f"bargain reached: {m.bargain_reached}, min gap {m.min_gap_m:.2f} m")

# %% [markdown]
# ## Its tables
# Every message of the run is in its log; the tables are the log's, as DataFrames.

# %%
states = run.states
states[states["vehicle"] == 1].tail()

# %%
run.network.groupby("link")["delay_ms"].describe()

# %% [markdown]
# ## A figure

# %%
fig = run.plot("sync")
fig

# %% [markdown]
# ## The run is reproducible from its log
# Every decision, made again from the inputs the log says it had:

# %%
run.replay_check().reproduced

# %% [markdown]
# ## A small sweep, your controller beside the paper's
# `examples/cacc.py` is Ploeg et al.'s CACC as a plug-in: a class the scenario names.

# %%
table = cc.sweep(cc.scenario("paper-emu-nonsymmetric", {"duration_s": 20}),
                 {"controller.kind": ["bargaining", "examples/cacc.py:PloegCacc"],
                  "network.v2v.delay_ms": [0, 200]}, jobs=2, progress=False)
table[["controller.kind", "network.v2v.delay_ms", "synchronized", "agreement_time_s", "min_gap_m"]]
