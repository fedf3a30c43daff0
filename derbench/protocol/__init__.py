"""The benchmark's protocol (issue 24), docs/protocol.md: named versioned tasks
(:mod:`~derbench.protocol.tasks`) and hashed held-out splits (:mod:`~derbench.protocol.splits`)."""
