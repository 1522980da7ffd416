import os

import jax

# Entry points enable float64; the library never does at import.
jax.config.update("jax_enable_x64", True)
# Compiled programs are cached between runs of the suite (first run compiles).
jax.config.update("jax_compilation_cache_dir", os.path.join(os.path.dirname(__file__), "..", ".jax_cache"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
