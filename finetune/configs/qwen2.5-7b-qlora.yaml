# The thesis's QLoRA run (6.9.3, Table 6), exactly: Qwen2.5-7B-Instruct in 4-bit NF4 with double
# quantization and bf16 compute, LoRA r 16 / alpha 32 / dropout 0.05 on all seven projections,
# one epoch over the 2,160 training examples, batch 1 x grad-accum 8, lr 2e-4 cosine with 10%
# warmup, paged AdamW 8-bit, 1,024 tokens, gradient checkpointing.
# Needs a CUDA GPU with ~12 GB and the model in the Hugging Face cache (or the Hub); it cannot
# run on the 2-core CPU machine (on CPU it would say so and fall back, for hours).
name: qwen2.5-7b-qlora
base_model: Qwen/Qwen2.5-7B-Instruct
dataset_n: 1200
dataset_seed: 0
load_in_4bit: true
bnb_4bit_quant_type: nf4
bnb_4bit_use_double_quant: true
bnb_4bit_compute_dtype: bfloat16
lora_r: 16
lora_alpha: 32
lora_dropout: 0.05
target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]
num_train_epochs: 1
per_device_train_batch_size: 1
gradient_accumulation_steps: 8
learning_rate: 2.0e-4
lr_scheduler_type: cosine
warmup_ratio: 0.1
optim: paged_adamw_8bit
max_length: 1024
gradient_checkpointing: true
bf16: true
logging_steps: 10
eval_steps: 100
