"""Real-time primitives of the host: SCHED_FIFO, CPU affinity, memory locking,
/dev/cpu_dma_latency, thread names, parent-death signals (rtctl.rt.realtime). The lowest
layer above the kernels: it imports nothing of rtctl but errors, schema, closing and the one
libc handle (rtctl.kernels.libc, at the bottom because the clock kernels need it too)."""
