"""How the method's programs run on this machine, below the method's code: the convolution
lowering for XLA:CPU (`conv`), the C library's memory (`host_memory`), the update step's lowered
program kept on disk (`program_cache`), the multi-process setup (`distributed`) and the compiled
steps the jobs call (`compiled`). Nothing here changes a computed value."""
