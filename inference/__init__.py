"""Inference: HMM messages, the BP-HMM sampler, observation functions, PAC bounds, planning."""
