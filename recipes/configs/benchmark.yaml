# The temporal benchmark: python recipes/benchmark.py [preset=cpu|gpu] [table=main|ablations]
defaults:
  - _self_
  - override hydra/job_logging: disabled
  - override hydra/hydra_logging: disabled

preset: cpu
table: main
runs_dir: runs/benchmark
results_dir: outputs/benchmark   # where this run writes its table (JSON, MD, PNG); the record is results/
publish: false               # also copy the table into results/ (the record README's tables are made from)
progress: false
only: null                   # a list of method names: run just those rows (the others are kept as they are)
rerun: false                 # with only: train those rows again even where the results file has them
jobs: null                   # rows trained at once (each in its own process, the cores shared out); null: the preset's

presets:
  cpu:                       # 2 CPU cores
    demo_episodes: 500       # per task (100 over-fitted: validation success fell as training went on)
    image_size: 32           # the cue and the cups stay visible at 32 px; training runs ~2x faster than at 64
    eval_episodes: 100       # per task, held-out seeds
    eval_envs: 10
    jobs: 2                  # two rows at once, 1 thread each: 1.37x the training steps of one row on both cores
                             # (bench_train_step.py threads=1, two at once, README); SB3 trains alone
    # how chunks become actions (config overrides that keep the weights; with several, each row
    # tests with the one that validates best): each step's own chunk, no action ensemble, the
    # paper's Mikasa-Robo and Libero protocol. CogACT's ensemble (the policy's own, K = 2, alpha
    # 0.1) averages in the chunk planned a step before, a memory outside the network that lifts
    # the reactive policy and costs MemoryVLA (tools/diagnose_execution.py, README)
    executions: [{execution: {ensemble_chunks: 1}}]
    # the run's checkpoint to test with it: best/ is kept during training by validating with the
    # policy's own execution (the ensemble), so tested without it final/ may validate better
    checkpoints: [best, final]
    select_episodes: 50      # validation seeds per task that choose the (checkpoint, execution) pair
    train:
      steps: 2500
      batch: 4               # 64 frames a step
      window: 16             # a window holds a memory task's cue and its decision, 9-13 frames later
      lr: 5e-4
      warmup: 100
      checkpoint_every: 250
      eval_every: 625        # validation seeds (not the test seeds); the best checkpoint is tested
      eval_episodes: 20
      overrides: {action: {chunk: 8}}   # the memory tasks' episodes are 15-30 steps long
      augment: {enabled: false}   # with the paper's augmentation the memory is not learned (table shell)
    world_model: {steps: 1500}  # fields of WorldModelTrainConfig, for the MemoryVLA++ methods
    tables:
      main:
        tasks: [ShellGameTouch, RememberColor3]
        # a 2-hour budget: training validates at the test's execution, so the best/ it keeps
        # (of its four validations, the last one final/'s) is tested without validating best/
        # and final/ again. The byte LM keeps the paper's prompt template (the bare prompt is
        # cheaper; docs/findings.md and table shell say what it cost the memory)
        train: &main_train {overrides: {execution: {ensemble_chunks: 1}}}
        checkpoints: [best]
        methods:
          reactive: {policy: reactive}
          memoryvla: {policy: memoryvla}
          memoryvla_pp: {policy: memoryvla_pp}   # world model adapted first on the same demos
          lstm: {policy: lstm, sampler: stream}
          framestack4: {policy: framestack4}
          sb3_ppo: {kind: sb3_ppo, minutes: 10}   # per task, reward-trained, no demos
          framestack8: {policy: framestack8}
      main_seed1:            # the main table's rows again from another seed (initial weights, batches,
        tasks: [ShellGameTouch, RememberColor3]   # diffusion draws), on its demos: the run-to-run spread
        demos_of: main
        train: *main_train   # and its settings
        checkpoints: [best]
        methods:
          memoryvla: {policy: memoryvla, seed: 1}
          framestack4: {policy: framestack4, seed: 1}
          reactive: {policy: reactive, seed: 1}
      joint:                 # the memory and history rows from 3 seeds, grouped by seed in results/benchmark_seeds.json,
        tasks: [ShellGameTouch, RememberColor3]   # every row with the memory arm's training settings (table shell:
        demos_of: main                            # the arm that learned ShellGameTouch-v1's memory from every seed)
        train: {<<: *main_train, probe_every: 250, steps: 3750}   # 1.5x the preset's: 1,250 on one task, 2,500 on both
        checkpoints: [best]
        by_seed: seeds
        methods:
          # a bank of 4 whose writes keep their gradient, chunks of 16, 16 windows of 4 that hold
          # the cue, noise toward high, and the training-only heads (aux, foresight weighted 4x,
          # the decision's place, its probabilities also the DiT's condition) reading the tokens'
          # mean, standardised; the first 1,250 steps on RememberColor3 alone, then both tasks
          memoryvla: &joint_memoryvla {policy: memoryvla, batch: 16, window: 4, decision_windows: true, noise_bias: all, curriculum_task: RememberColor3, curriculum_steps: 1250, overrides: {action: &arm_heads {chunk: 16, aux_weight: 1.0, aux_tokens: mean, foresight_weight: 4.0, readout_norm: true, choice_weight: 1.0, choice_condition: true}, memory: {backprop_writes: true, length: 4}}}
          memoryvla_seed1: {<<: *joint_memoryvla, seed: 1}
          memoryvla_seed2: {<<: *joint_memoryvla, seed: 2}
          memoryvla_one_entry: {kind: counterfactual, of: memoryvla, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_seed1_one_entry: {kind: counterfactual, of: memoryvla_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_seed2_one_entry: {kind: counterfactual, of: memoryvla_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          reactive: &joint_reactive {policy: reactive, batch: 16, window: 4, decision_windows: true, noise_bias: all, curriculum_task: RememberColor3, curriculum_steps: 1250, overrides: {action: *arm_heads}}
          reactive_seed1: {<<: *joint_reactive, seed: 1}
          reactive_seed2: {<<: *joint_reactive, seed: 2}
          framestack8: &joint_framestack8 {<<: *joint_reactive, policy: framestack8}
          framestack8_seed1: {<<: *joint_framestack8, seed: 1}
          framestack8_seed2: {<<: *joint_framestack8, seed: 2}
          # streams carry the state over whole episodes: the cue always comes before its decision
          lstm: &joint_lstm {policy: lstm, sampler: stream, noise_bias: all, curriculum_task: RememberColor3, curriculum_steps: 1250, overrides: {action: *arm_heads}}
          lstm_seed1: {<<: *joint_lstm, seed: 1}
          lstm_seed2: {<<: *joint_lstm, seed: 2}
      main_5000:             # main-table rows on its demos with twice its steps (not the table's budget):
        tasks: [ShellGameTouch, RememberColor3]   # is the joint table's unused memory a matter of frames per task?
        demos_of: main
        train: *main_train
        checkpoints: [best]
        methods:
          memoryvla_5000: {policy: memoryvla, steps: 5000, eval_every: 1250}
          framestack4_5000: {policy: framestack4, steps: 5000, eval_every: 1250}   # the best 2,500-step row, as long
          reactive_5000: {policy: reactive, steps: 5000, eval_every: 1250}   # memory off, as long
          memoryvla_5000_seed1: {policy: memoryvla, steps: 5000, eval_every: 1250, seed: 1}   # its run-to-run spread
          memoryvla_5000_seed2: {policy: memoryvla, steps: 5000, eval_every: 1250, seed: 2}
          memoryvla_pp_5000: {policy: memoryvla_pp, steps: 5000, eval_every: 1250}   # imagination too, as long
          lstm_5000: {policy: lstm, sampler: stream, steps: 5000, eval_every: 1250}   # the recurrent baseline, as long
          framestack8_5000: {policy: framestack8, steps: 5000, eval_every: 1250}
          memoryvla_pp_5000_seed1: {policy: memoryvla_pp, steps: 5000, eval_every: 1250, seed: 1}   # its spread
      main_variants:         # the main table's MemoryVLA changed one thing at a time, on its demos and
        tasks: [ShellGameTouch, RememberColor3]   # settings: what keeps its memory from being learned? (README)
        demos_of: main
        train: *main_train
        checkpoints: [best]
        methods:
          memoryvla_constant: {policy: memoryvla, schedule: constant}   # no cosine decay after the warm-up
          memoryvla_constant_seed1: {policy: memoryvla, schedule: constant, seed: 1}
          memoryvla_fusion_add: {policy: memoryvla, overrides: {memory: {fusion: add}}}   # 49% in table ablations
          memoryvla_fusion_add_seed1: {policy: memoryvla, seed: 1, overrides: {memory: {fusion: add}}}
          memoryvla_pp_fusion_add: {policy: memoryvla_pp, overrides: {memory: {fusion: add}}}   # imagination too
          memoryvla_fusion_add_seed2: {policy: memoryvla, seed: 2, overrides: {memory: {fusion: add}}}
          memoryvla_seed2: {policy: memoryvla, seed: 2}   # the gate from the same seed, for the pair
          memoryvla_pp: {policy: memoryvla_pp}   # the gated MemoryVLA++ at these settings, the sum's pair
          memoryvla_pp_fusion_add_seed1: {policy: memoryvla_pp, seed: 1, overrides: {memory: {fusion: add}}}
          memoryvla_fusion_add_seed3: {policy: memoryvla, seed: 3, overrides: {memory: {fusion: add}}}   # a fourth seed
          memoryvla_seed3: {policy: memoryvla, seed: 3}   # the gate from it, for the pair
      shell:                 # one memory task alone (twice the main table's frames of it), and augmentation
        tasks: [ShellGameTouch]
        train: &probed {probe_every: 250}   # the memory probe (out_dir/probes.json): when the decision error falls
        methods:
          memoryvla: {policy: memoryvla}
          # memoryvla tested with a bank of one entry (the previous frame): a task that tests
          # memory over its delay gives such a policy chance
          memoryvla_one_entry: {kind: counterfactual, of: memoryvla, overrides: {memory: {length: 1, consolidation: fifo}}}
          # the memory signal made dense (windows with a decision hold the cue, decision frames
          # weighted 4x and drawn at high noise) and retrieval keys that start as the queries
          memoryvla_dense: &dense {policy: memoryvla, decision_windows: true, decision_weight: 4.0, noise_bias: decisions, overrides: {memory: {key_init: query}}}
          memoryvla_dense_one_entry: {kind: counterfactual, of: memoryvla_dense, overrides: {memory: {length: 1, consolidation: fifo}}}
          # an auxiliary head regresses the chunk from the tokens the DiT reads: a noise-free
          # path from the action to the retrieval (training only); alone and with the dense signal
          memoryvla_aux: &aux {policy: memoryvla, overrides: {action: {aux_weight: 1.0}}}
          memoryvla_aux_one_entry: {kind: counterfactual, of: memoryvla_aux, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense_aux: &dense_aux {policy: memoryvla, decision_windows: true, decision_weight: 4.0, noise_bias: decisions, overrides: {memory: {key_init: query}, action: {aux_weight: 1.0}}}
          memoryvla_dense_aux_one_entry: {kind: counterfactual, of: memoryvla_dense_aux, overrides: {memory: {length: 1, consolidation: fifo}}}
          # a bank of 4 (the paper's L is 16): a window's frames overfill it, so the merge folds
          # the alike delay frames together and the cue stays an entry of its own
          memoryvla_length4: &length4 {policy: memoryvla, overrides: {memory: {length: 4}}}
          memoryvla_length4_one_entry: {kind: counterfactual, of: memoryvla_length4, overrides: {memory: {length: 1, consolidation: fifo}}}
          # the auxiliary head reading every perceptual token (where the cue was), not their mean
          memoryvla_aux_all: {policy: memoryvla, overrides: {action: {aux_weight: 1.0, aux_tokens: all}}}
          memoryvla_aux_all_one_entry: {kind: counterfactual, of: memoryvla_aux_all, overrides: {memory: {length: 1, consolidation: fifo}}}
          # writes keep their gradient within the window: the cue's entries can learn to be found
          memoryvla_bptt: {policy: memoryvla, overrides: {memory: {backprop_writes: true}}}
          memoryvla_bptt_one_entry: {kind: counterfactual, of: memoryvla_bptt, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_bptt_aux: {policy: memoryvla, overrides: {memory: {backprop_writes: true}, action: {aux_weight: 1.0}}}
          memoryvla_bptt_aux_one_entry: {kind: counterfactual, of: memoryvla_bptt_aux, overrides: {memory: {length: 1, consolidation: fifo}}}
          # the auxiliary head with twice the steps: is the v1 plateau a matter of steps?
          memoryvla_aux_5000: {policy: memoryvla, steps: 5000, eval_every: 1250, overrides: {action: {aux_weight: 1.0}}}
          memoryvla_aux_5000_one_entry: {kind: counterfactual, of: memoryvla_aux_5000, overrides: {memory: {length: 1, consolidation: fifo}}}
          # every switch toward a dense memory signal at once: the paper's chunk of 16 (a chunk
          # planned in the delay holds the reach), writes that keep their gradient, the auxiliary
          # head on every token, timesteps toward high noise, windows that hold the cue; and
          # the same with a bank of 4 (fewer keys to find the cue among)
          memoryvla_dense16: {policy: memoryvla, decision_windows: true, noise_bias: all, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all}, memory: {backprop_writes: true}}}
          memoryvla_dense16_one_entry: {kind: counterfactual, of: memoryvla_dense16, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4: &dense16_length4 {policy: memoryvla, decision_windows: true, noise_bias: all, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all}, memory: {backprop_writes: true, length: 4}}}
          memoryvla_dense16_length4_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_seed1: {<<: *dense16_length4, seed: 1}
          memoryvla_dense16_length4_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_seed2: {<<: *dense16_length4, seed: 2}
          memoryvla_dense16_length4_seed2_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_seed3: {<<: *dense16_length4, seed: 3}
          memoryvla_dense16_length4_seed3_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_seed3, overrides: {memory: {length: 1, consolidation: fifo}}}
          # the same arm with twice the steps, from each seed: is the plateau a matter of steps?
          memoryvla_dense16_length4_5000: &dense16_length4_5000 {<<: *dense16_length4, steps: 5000, eval_every: 1250}
          memoryvla_dense16_length4_5000_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_5000, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_5000_seed1: {<<: *dense16_length4_5000, seed: 1}
          memoryvla_dense16_length4_5000_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_5000_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_5000_seed2: {<<: *dense16_length4_5000, seed: 2}
          memoryvla_dense16_length4_5000_seed2_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_5000_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          # screened from a seed the arm failed on (their probes; stopped where they showed no
          # emergence): retrieval learnable from the start (keys first projected with the queries'
          # weights; QK-norm; the gate opened toward the memory) and decision frames weighted 4x
          memoryvla_dense16_length4_key_query_seed1: {<<: *dense16_length4, seed: 1, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all}, memory: {backprop_writes: true, length: 4, key_init: query}}}
          memoryvla_dense16_length4_qk_norm_seed1: {<<: *dense16_length4, seed: 1, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all}, memory: {backprop_writes: true, length: 4, qk_norm: true}}}
          memoryvla_dense16_length4_gate2_seed1: {<<: *dense16_length4, seed: 1, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all}, memory: {backprop_writes: true, length: 4, gate_bias: 2.0}}}
          memoryvla_dense16_length4_decision4_seed1: {<<: *dense16_length4, seed: 1, decision_weight: 4.0}
          # the bank holds the encoder's tokens, not the fused ones (memory.write=raw)
          memoryvla_dense16_length4_write_raw_seed1: {<<: *dense16_length4, seed: 1, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all}, memory: {backprop_writes: true, length: 4, write: raw}}}
          memoryvla_dense16_length4_write_raw_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_write_raw_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          # retrieval by place: the tokens' places on the queries and keys, the keys first projected
          # with the queries' weights (a current token starts by looking up the stored tokens at its place)
          memoryvla_dense16_length4_place_seed1: &dense16_length4_place {<<: *dense16_length4, seed: 1, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all}, memory: {backprop_writes: true, length: 4, key_init: query, token_position: true}}}
          memoryvla_dense16_length4_place_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_place_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_place_seed2: {<<: *dense16_length4_place, seed: 2}
          memoryvla_dense16_length4_place_seed2_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_place_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_place: {<<: *dense16_length4_place, seed: 0}
          memoryvla_dense16_length4_place_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_place, overrides: {memory: {length: 1, consolidation: fifo}}}
          # foresight: every frame before the decision also regresses the decision's chunk
          # (action.foresight_weight), so the cue frames and the delay carry a target the cue decides
          memoryvla_dense16_length4_foresight: &dense16_length4_foresight {<<: *dense16_length4, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all, foresight_weight: 1.0}, memory: {backprop_writes: true, length: 4}}}
          memoryvla_dense16_length4_foresight_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight_seed1: {<<: *dense16_length4_foresight, seed: 1}
          memoryvla_dense16_length4_foresight_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight_seed2: {<<: *dense16_length4_foresight, seed: 2}
          memoryvla_dense16_length4_foresight_seed2_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          # and its read-out heads standardising what they read (action.readout_norm)
          memoryvla_dense16_length4_foresight_norm: &dense16_length4_foresight_norm {<<: *dense16_length4, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all, foresight_weight: 1.0, readout_norm: true}, memory: {backprop_writes: true, length: 4}}}
          memoryvla_dense16_length4_foresight_norm_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_norm, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight_norm_seed1: {<<: *dense16_length4_foresight_norm, seed: 1}
          memoryvla_dense16_length4_foresight_norm_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_norm_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight_norm_seed2: {<<: *dense16_length4_foresight_norm, seed: 2}
          memoryvla_dense16_length4_foresight_norm_seed2_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_norm_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          # the heads reading the perceptual tokens' mean, not each token: the cue frame's
          # answer must then be in what a retrieval that averages an entry's tokens brings back
          memoryvla_dense16_length4_foresight_mean_norm_seed1: &dense16_length4_foresight_mean_norm {<<: *dense16_length4, seed: 1, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: mean, foresight_weight: 1.0, readout_norm: true}, memory: {backprop_writes: true, length: 4}}}
          memoryvla_dense16_length4_foresight_mean_norm_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_mean_norm_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight_mean_norm_seed2: {<<: *dense16_length4_foresight_mean_norm, seed: 2}
          memoryvla_dense16_length4_foresight_mean_norm_seed2_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_mean_norm_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight_mean_norm: {<<: *dense16_length4_foresight_mean_norm, seed: 0}
          memoryvla_dense16_length4_foresight_mean_norm_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_mean_norm, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight_mean_norm_seed3: {<<: *dense16_length4_foresight_mean_norm, seed: 3}
          memoryvla_dense16_length4_foresight_mean_norm_seed3_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_mean_norm_seed3, overrides: {memory: {length: 1, consolidation: fifo}}}
          # retrieval by place with the foresight target and standardised heads: a current token
          # starts by looking up the stored tokens at its place, where the ball's cup is in the cue's entry
          memoryvla_dense16_length4_place_foresight_norm_seed1: &dense16_length4_place_foresight_norm {<<: *dense16_length4, seed: 1, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all, foresight_weight: 1.0, readout_norm: true}, memory: {backprop_writes: true, length: 4, key_init: query, token_position: true}}}
          memoryvla_dense16_length4_place_foresight_norm_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_place_foresight_norm_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_place_foresight_norm_seed2: {<<: *dense16_length4_place_foresight_norm, seed: 2}
          memoryvla_dense16_length4_place_foresight_norm_seed2_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_place_foresight_norm_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_place_foresight_norm: {<<: *dense16_length4_place_foresight_norm, seed: 0}
          memoryvla_dense16_length4_place_foresight_norm_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_place_foresight_norm, overrides: {memory: {length: 1, consolidation: fifo}}}
          # the reactive policy with the mean-reading foresight arm's settings that apply to it
          reactive_dense16_foresight_mean_norm: &reactive_dense16_foresight_mean_norm {policy: reactive, decision_windows: true, noise_bias: all, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: mean, foresight_weight: 1.0, readout_norm: true}}}
          # the foresight term weighted 4x: does the cue frame learn to show the answer sooner?
          # And with one noise draw per window (a step at 0.6x the time)
          memoryvla_dense16_length4_foresight4_mean_norm_seed1: &foresight4 {<<: *dense16_length4_foresight_mean_norm, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: mean, foresight_weight: 4.0, readout_norm: true}, memory: {backprop_writes: true, length: 4}}}
          memoryvla_dense16_length4_foresight4_mean_norm_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight4_mean_norm_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight4_mean_norm_seed2: {<<: *foresight4, seed: 2}
          memoryvla_dense16_length4_foresight4_mean_norm_seed2_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight4_mean_norm_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight4_mean_norm_seed3: {<<: *foresight4, seed: 3}
          memoryvla_dense16_length4_foresight4_mean_norm_seed3_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight4_mean_norm_seed3, overrides: {memory: {length: 1, consolidation: fifo}}}
          # the same arm, its 64 frames a step as 16 windows of 4 (each with a decision holds the cue):
          # 16 decisions a step where 4 windows of 16 hold 4 (preset=memory)
          memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed1: &foresight4_b16w4 {<<: *foresight4, seed: 1, batch: 16, window: 4}
          memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed2: {<<: *foresight4_b16w4, seed: 2}
          memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed2_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed2, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed3: {<<: *foresight4_b16w4, seed: 3}
          memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed3_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight4_mean_norm_b16w4_seed3, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense16_length4_foresight4_mean_norm_repeat1_seed1: {<<: *dense16_length4_foresight_mean_norm, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: mean, foresight_weight: 4.0, readout_norm: true, repeat: 1}, memory: {backprop_writes: true, length: 4}}}
          memoryvla_dense16_length4_foresight4_mean_norm_repeat1_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight4_mean_norm_repeat1_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          # the mean-reading arm without the foresight head: is foresight the lever, or the heads' reading?
          memoryvla_dense16_length4_mean_norm_seed1: {<<: *dense16_length4, seed: 1, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: mean, readout_norm: true}, memory: {backprop_writes: true, length: 4}}}
          memoryvla_dense16_length4_mean_norm_seed1_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_mean_norm_seed1, overrides: {memory: {length: 1, consolidation: fifo}}}
          reactive: {policy: reactive}
          # the reactive policy with the dense arm's settings that apply to it (chunk 16, the
          # auxiliary head, timesteps toward high noise, windows that hold the cue)
          reactive_dense16: {policy: reactive, decision_windows: true, noise_bias: all, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all}}}
          memoryvla_clip_aug: {policy: memoryvla, augment: {per: clip}}     # one draw per training row
          reactive_frame_aug: {policy: reactive, augment: {per: frame}}     # the paper's per-frame draws
          memoryvla_frame_aug: {policy: memoryvla, augment: {per: frame}}
          # the byte LM given the instruction alone, without the paper's template (cheaper: README)
          memoryvla_bare_prompt: {policy: memoryvla, overrides: {cognition: {prompt: "{instruction}"}}}
          memoryvla_seed1: {policy: memoryvla, seed: 1}   # the pair again from another seed
          memoryvla_bare_prompt_seed1: {policy: memoryvla, seed: 1, overrides: {cognition: {prompt: "{instruction}"}}}
          # half the steps: this task's frames in the joint main table (80k), the other task's rows left out
          memoryvla_1250: {policy: memoryvla, steps: 1250, eval_every: 625}
          memoryvla_1250_seed1: {policy: memoryvla, steps: 1250, eval_every: 625, seed: 1}
      cost:                  # the LM's layout and tokeniser: is the memory learned as well? (table shell's demos)
        tasks: [ShellGameTouch]
        demos_of: shell
        methods:
          # the defaults: the prompt first (its keys and values once per distinct prompt), byte tokens
          memoryvla_prompt_first_bytes: {policy: memoryvla, overrides: {cognition: {layout: prompt_first, tokenizer: bytes}}}
          memoryvla_prompt_first_bytes_seed1: {policy: memoryvla, seed: 1, overrides: {cognition: {layout: prompt_first, tokenizer: bytes}}}
          # the paper's order: every frame its own pass over the prompt
          memoryvla_visual_first: {policy: memoryvla, overrides: {cognition: {layout: visual_first, tokenizer: bytes}}}
          memoryvla_visual_first_seed1: {policy: memoryvla, seed: 1, overrides: {cognition: {layout: visual_first, tokenizer: bytes}}}
          # the prompt first on BPE tokens (a word a token): cheaper still
          memoryvla_prompt_first_bpe: {policy: memoryvla, overrides: {cognition: {layout: prompt_first, tokenizer: bpe}}}
          memoryvla_prompt_first_bpe_seed1: {policy: memoryvla, seed: 1, overrides: {cognition: {layout: prompt_first, tokenizer: bpe}}}
          # one noise draw per window instead of the default four: a third of the step's FLOPs
          memoryvla_repeat1: {policy: memoryvla, overrides: {cognition: {layout: prompt_first, tokenizer: bytes}, action: {repeat: 1}}}
          memoryvla_repeat1_seed1: {policy: memoryvla, seed: 1, overrides: {cognition: {layout: prompt_first, tokenizer: bytes}, action: {repeat: 1}}}
      ablations_shell:       # the memory ablations where the memory is learned: ShellGameTouch alone,
        tasks: [ShellGameTouch]   # on table shell's demos (rows of the same recipe there are kept, not rerun)
        demos_of: shell
        methods:
          memoryvla: {policy: memoryvla}
          fusion_add: {policy: memoryvla, overrides: {memory: {fusion: add}}}
          consolidation_fifo: {policy: memoryvla, overrides: {memory: {consolidation: fifo}}}
          no_timestep_encoding: {policy: memoryvla, overrides: {memory: {timestep_encoding: false}}}
          perceptual_only: {policy: memoryvla, overrides: {memory: {streams: perceptual}}}
          cognitive_only: {policy: memoryvla, overrides: {memory: {streams: cognitive}}}
          length4: {policy: memoryvla, overrides: {memory: {length: 4}}}
          length4_fifo: {policy: memoryvla, overrides: {memory: {length: 4, consolidation: fifo}}}   # training
          length64: {policy: memoryvla, overrides: {memory: {length: 64}}}   # windows (8) fill only a bank of 4
      remember:              # the other memory task alone (as table shell)
        tasks: [RememberColor3]
        train: *probed
        methods:
          memoryvla: {policy: memoryvla}
          memoryvla_one_entry: {kind: counterfactual, of: memoryvla, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense: *dense
          memoryvla_dense_one_entry: {kind: counterfactual, of: memoryvla_dense, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_aux: *aux
          memoryvla_aux_one_entry: {kind: counterfactual, of: memoryvla_aux, overrides: {memory: {length: 1, consolidation: fifo}}}
          memoryvla_dense_aux: *dense_aux
          memoryvla_dense_aux_one_entry: {kind: counterfactual, of: memoryvla_dense_aux, overrides: {memory: {length: 1, consolidation: fifo}}}
          reactive: {policy: reactive}
          memoryvla_bptt: {policy: memoryvla, overrides: {memory: {backprop_writes: true}}}   # writes keep their gradient
          memoryvla_shared_qk: {policy: memoryvla, overrides: {memory: {shared_qk: true}}}   # retrieval by content from the start
          length4: {policy: memoryvla, overrides: {memory: {length: 4}}}   # the merge folds the delay frames together
          memoryvla_conv_stem: {policy: memoryvla, overrides: {vision: {stem: conv}}}   # tokens say what, not where
          reactive_conv_stem: {policy: reactive, overrides: {vision: {stem: conv}}}
          framestack8_conv_stem: {policy: framestack8, overrides: {vision: {stem: conv}}}   # the cue in view: is the match learned?
          # the arm that learns ShellGameTouch-v1's memory from every seed (table shell), and the
          # reactive policy with its settings
          memoryvla_dense16_length4_foresight_mean_norm: {<<: *dense16_length4_foresight_mean_norm, seed: 0}
          memoryvla_dense16_length4_foresight_mean_norm_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_mean_norm, overrides: {memory: {length: 1, consolidation: fifo}}}
          reactive_dense16_foresight_mean_norm: *reactive_dense16_foresight_mean_norm
          # retrieval keys first projected with the queries' weights (a choice cube starts by
          # attending to the stored cube most like it, the cue when their colours match) and the
          # heads reading every token: which choice matched the cue is where it is, lost in the mean
          memoryvla_dense16_length4_foresight_all_norm_key_query: {<<: *dense16_length4_foresight_mean_norm, seed: 0, overrides: {action: {chunk: 16, aux_weight: 1.0, aux_tokens: all, foresight_weight: 1.0, readout_norm: true}, memory: {backprop_writes: true, length: 4, key_init: query}}}
          memoryvla_dense16_length4_foresight_all_norm_key_query_one_entry: {kind: counterfactual, of: memoryvla_dense16_length4_foresight_all_norm_key_query, overrides: {memory: {length: 1, consolidation: fifo}}}
      remember2k:            # table remember with 4x the demos: on the v0 tasks the colour match needed ~2,000
        tasks: [RememberColor3]   # even with the cue frame given; on v1 it takes 250 (tools/diagnose_matching.py)
        demo_episodes: 2000
        methods:
          memoryvla: {policy: memoryvla}
          reactive: {policy: reactive}
          memoryvla_6250: {policy: memoryvla, steps: 6250, eval_every: 1250}   # 2.5x the decision frames seen
          memoryvla_conv_stem_6250: {policy: memoryvla, steps: 6250, eval_every: 1250, overrides: {vision: {stem: conv}}}
      imagination:           # MemoryVLA++ vs MemoryVLA on the moving-object tasks
        tasks: [InterceptMedium, ConveyorPickMid]
        train: &dynamic_train {batch: 8, window: 8}   # no cue to hold in a window with its decision
        methods:
          memoryvla: {policy: memoryvla}
          memoryvla_pp: {policy: memoryvla_pp}   # world model adapted first on the same demos
      static:                # the static control of table imagination: picking a cube that does not move,
        tasks: [PickPlace]   # trained as table imagination trains (its rows' grasps are measured)
        train: *dynamic_train
        methods:
          reactive: {policy: reactive}
          # the action expert told where each perceptual token sits (action.perceptual_position)
          reactive_position: {policy: reactive, overrides: {action: {perceptual_position: true}}}
          # and the towers conditioned on the instruction's words at their conv stems
          # (vision.instruction_film, vision.stem=conv): the named cube picked out before pooling
          reactive_grounded: &static_grounded
            policy: reactive
            overrides: {action: {perceptual_position: true}, vision: {stem: conv, instruction_film: true}}
          reactive_grounded_seed1: {<<: *static_grounded, seed: 1}
          reactive_grounded_seed2: {<<: *static_grounded, seed: 2}
      imagination_grounded:  # table imagination from 3 seeds (results/benchmark_imagination_seeds.json), both
        tasks: [InterceptMedium, ConveyorPickMid]   # methods grounded as table static's reactive_grounded:
        demos_of: imagination                       # a moving cube must first be found to be picked
        train: *dynamic_train
        by_seed: imagination_seeds
        controls: {static: [reactive_grounded, reactive_grounded_seed1, reactive_grounded_seed2]}
        methods:
          memoryvla: &grounded_memoryvla
            policy: memoryvla
            overrides: {action: {perceptual_position: true}, vision: {stem: conv, instruction_film: true}}
          memoryvla_pp: &grounded_memoryvla_pp {<<: *grounded_memoryvla, policy: memoryvla_pp}
          memoryvla_seed1: {<<: *grounded_memoryvla, seed: 1}
          memoryvla_pp_seed1: {<<: *grounded_memoryvla_pp, seed: 1}
          memoryvla_seed2: {<<: *grounded_memoryvla, seed: 2}
          memoryvla_pp_seed2: {<<: *grounded_memoryvla_pp, seed: 2}
      imagination_5000:      # table imagination's rows on its demos with twice its steps (as main_5000)
        tasks: [InterceptMedium, ConveyorPickMid]
        demos_of: imagination
        train: *dynamic_train
        methods:
          memoryvla_5000: {policy: memoryvla, steps: 5000, eval_every: 1250}
          memoryvla_pp_5000: {policy: memoryvla_pp, steps: 5000, eval_every: 1250}
      ablations:
        tasks: [ShellGameTouch, RememberColor3]
        methods:
          memoryvla: {policy: memoryvla}   # the defaults: L 16, gate, merge, timestep encoding, both streams
          length4: {policy: memoryvla, overrides: {memory: {length: 4}}}
          length64: {policy: memoryvla, overrides: {memory: {length: 64}}}
          fusion_add: {policy: memoryvla, overrides: {memory: {fusion: add}}}
          consolidation_fifo: {policy: memoryvla, overrides: {memory: {consolidation: fifo}}}
          no_timestep_encoding: {policy: memoryvla, overrides: {memory: {timestep_encoding: false}}}
          perceptual_only: {policy: memoryvla, overrides: {memory: {streams: perceptual}}}
          cognitive_only: {policy: memoryvla, overrides: {memory: {streams: cognitive}}}
  smoke:                     # every kind of method end to end in a minute or two (the tests run it): not a result
    demo_episodes: 5
    image_size: 32
    eval_episodes: 2
    eval_envs: 2
    jobs: 2                  # the rows in two worker processes, as the CPU preset's
    executions: [{}, {execution: {ensemble_chunks: 1}}]   # two, so the choice on validation seeds runs
    checkpoints: [best, final]   # runs here keep only final/ (no validation while training)
    select_episodes: 2
    train: {steps: 2, batch: 2, window: 2, lr: 5e-4, warmup: 1, checkpoint_every: 2, eval_every: 0,
            eval_episodes: 0, overrides: {action: {chunk: 4, inference_steps: 2}}}   # 2 denoising steps: a quick rollout
    world_model: {steps: 2, vae_steps: 1, batch: 2, eval_clips: 1, eval_steps_full: 1}
    tables:
      main:
        tasks: [ShellGameTouch]
        demo_episodes: 3     # a table's own demo count (the preset's is 5)
        methods:
          reactive: {policy: reactive}
          memoryvla_pp: {policy: memoryvla_pp}
          memoryvla_pp_one_entry: {kind: counterfactual, of: memoryvla_pp, overrides: {memory: {length: 1, consolidation: fifo}}}
          sb3_ppo: {kind: sb3_ppo, minutes: 0.02}
      ablations:
        tasks: [ShellGameTouch]
        demos_of: main
        methods:
          reactive: {policy: reactive}
          fusion_add: {policy: memoryvla, overrides: {memory: {fusion: add}}}
      joint:
        tasks: [ShellGameTouch]
        demos_of: main
        by_seed: seeds
        methods:
          reactive: {policy: reactive}
          reactive_seed1: {policy: reactive, seed: 1}
  gpu:                       # one GPU: the whole suite, longer training
    demo_episodes: 2000      # per task: the GPU budget's demos
    image_size: 64
    eval_episodes: 100
    eval_envs: 20
    jobs: 1                  # one GPU: one row at a time
    executions: [{execution: {ensemble_chunks: 1}}]   # as the CPU preset's
    checkpoints: [best, final]
    select_episodes: 50
    train: {steps: 20000, batch: 32, window: 16, lr: 3e-4, warmup: 500, checkpoint_every: 1000,
            eval_every: 5000, eval_episodes: 20}
    world_model: {steps: 3000, batch: 32}
    tables:
      main:
        tasks: [ShellGameTouch, RememberColor3, RememberColor5, RememberColor9, PushButtonsInOrder,
                InterceptSlow, InterceptMedium, InterceptFast, ConveyorPickLow, ConveyorPickMid,
                ConveyorPickHigh, PickPlace]
        methods:
          reactive: {policy: reactive}
          memoryvla: {policy: memoryvla}
          memoryvla_pp: {policy: memoryvla_pp}
          framestack4: {policy: framestack4}
          framestack8: {policy: framestack8}
          lstm: {policy: lstm, sampler: stream}
          sb3_ppo: {kind: sb3_ppo, minutes: 60}
      ablations:
        tasks: [ShellGameTouch, RememberColor3, InterceptMedium, ConveyorPickMid]
        methods:
          memoryvla: {policy: memoryvla}   # the defaults: L 16, gate, merge, timestep encoding, both streams
          length4: {policy: memoryvla, overrides: {memory: {length: 4}}}
          length64: {policy: memoryvla, overrides: {memory: {length: 64}}}
          fusion_add: {policy: memoryvla, overrides: {memory: {fusion: add}}}
          consolidation_fifo: {policy: memoryvla, overrides: {memory: {consolidation: fifo}}}
          no_timestep_encoding: {policy: memoryvla, overrides: {memory: {timestep_encoding: false}}}
          perceptual_only: {policy: memoryvla, overrides: {memory: {streams: perceptual}}}
          cognitive_only: {policy: memoryvla, overrides: {memory: {streams: cognitive}}}
          integration_add: {policy: memoryvla_pp, overrides: {imagination: {integration: add}}}
          denoise3: {policy: memoryvla_pp, overrides: {imagination: {denoise_steps: 3}}}

hydra:
  run:
    dir: .
  output_subdir: null
