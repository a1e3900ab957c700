# A few steps on the tiny random Qwen2 built by finetune/tiny.py: exercises the whole pipeline
# (dataset, masking, LoRA, saving, loading, export) in seconds. It learns nothing useful.
name: tiny
base_model: tiny
dataset_n: 60
lora_r: 4
lora_alpha: 8
max_steps: 2
per_device_train_batch_size: 2
gradient_accumulation_steps: 1
per_device_eval_batch_size: 2
eval_limit: 4
optim: adamw_torch
gradient_checkpointing: false
logging_steps: 1
torch_threads: 1
max_length: 2048             # the tiny word-level tokenizer makes ~850-1,030-token examples
