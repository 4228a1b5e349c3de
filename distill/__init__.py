"""Teacher-to-student distillation, fine-tuning on demonstrations, and export for on-device inference."""
