"""The physics core: the modal model of the bimorph (model), the references it tracks
(reference), the controller's gains (controller), the plant's surroundings (simenv), the
offline closed-loop simulation on the compiled kernels (sim), its metrics, model mismatch,
and the sampled loop's stability margins (margins). No I/O, no threads, no sockets."""
