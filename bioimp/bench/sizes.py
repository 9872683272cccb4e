"""The benchmark's names and default sizes, apart from the code that runs it (no JAX import), so
the command line can offer them as defaults without loading the simulator."""

BENCH_BACKENDS = ("chain", "mjx", "mujoco", "naive", "physics", "rollout")
# the backends whose rows the suite times (`bioimp.sim.JAX_BACKENDS`), and its default
JAX_BENCH_BACKENDS = ("chain", "mjx")
SUITE_BACKENDS = ("mjx",)
DEFAULT_BATCH = 64
DEFAULT_STEPS = 2000  # 1 s at the arm's 2000 Hz
SUITE_PARTS = (
    "parity",
    "compile",
    "forward",
    "gradient",
    "cpu",
    "forward-variants",
    "gradient-variants",
    "profile",
    "fit",
    "fit-host",
    "plant",
)
DEFAULT_PARTS = ("parity", "compile", "forward", "gradient", "cpu", "fit")
SUITE_BATCHES = (1024, 4096, 16384, 32768, 65536, 131072, 262144)
GRAD_BATCH = 4096
C_BATCH = 1024
VARIANT_BATCH = 32768
COMPILE_BATCH = 4096  # the compile rows' batch at most: compile time, not throughput
CEILING_REPS = 5  # turns of the C backend against MuJoCo's rollout
PROFILE_STEPS = 200  # a small trace in which every loop level of the programs runs
