"""The paced 20 kHz loop as a running thing: the Engine (engine: the loop thread on a
driver, commands in, status out), every array the loop works on (arrays), the parameter
blocks it reads each tick (params), the shared memory they live in (shm), the loop's
timing statistics (loopstats) and the foreground runner behind ``rtctl run`` (runner)."""
