"""The MJX backend: `backend` (`MjxBatchedEnv`, the `BatchedEnv` over a pure-JAX task core), `env`
(brax's env type over the same cores: `MjxEnv`, `make_brax_env`), `compile` (how MJX programs
compile and are stored), `scene` (the declared recipe that makes a stock model a fast MJX scene),
`geometry` (the model edits MJX needs) and `brax_compat` (brax on this jax)."""
