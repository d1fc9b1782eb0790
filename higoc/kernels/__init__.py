"""Code that exists only for speed: the AMX C kernels and their builder, the fused planner
objective, oneDNN fast paths and the allocator tuning. Each computes what a readable reference
in higoc.algos or higoc.planning computes, and is tested against it."""
