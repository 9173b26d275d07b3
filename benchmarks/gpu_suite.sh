#!/usr/bin/env bash
# The GPU measurements of the project in one go, each stage under its own time limit, so one
# lent machine session (10 minutes a command) produces every number. Results land in $OUT/*.jsonl.
#   bash benchmarks/gpu_suite.sh priority    # the headline numbers, if one session is all
#   bash benchmarks/gpu_suite.sh envs        # env steps/s (hand, arm), renderer frames/s
#   bash benchmarks/gpu_suite.sh train       # fused-loop throughput targets (issue 7)
#   bash benchmarks/gpu_suite.sh scaling     # seeds, dreamerv3 vs scaffolder, host loop
# The plan for the next lent session, in this order (each stands on its own; learn_side and
# compile_pair ran on 2026-12-14, third session; the sessions of 2026-12-17 and 2026-12-18
# got no machine). The code since then (the finite check's barrier, one rollout scan for both
# actors) has no GPU number at all: train_small and profile measure it.
# The small-size stage comes first: it holds four targets with no GPU record at all. If the
# device time left allows one short call only, run train_quick with SIDE_LIMIT set to fit it.
#   bash benchmarks/gpu_suite.sh train_small    # the small-size targets and host loop, 5 side by side
#   bash benchmarks/gpu_suite.sh profile        # where the large update's time goes; fused or not
#   (train_profile: the two in one call, host loop and variants left out, if one call is all)
#   bash benchmarks/gpu_suite.sh compile_next   # issue 7: large time to first step, 3 settings; dreamerv3
#   bash benchmarks/gpu_suite.sh compile_warm   # the large run alone: cold, then warm cache
#   bash benchmarks/gpu_suite.sh compile_parts  # each part's GPU compile, 3 XLA settings
# Older stages:
#   bash benchmarks/gpu_suite.sh train_side|envs_side|learn_side
#       # the plan for three calls: side by side behind a compile barrier (see `together`).
#       # 30 device minutes hold three such calls only if the machine stays warm between them
#       # (it goes back 30 s after a call): fire each next call as soon as the last returns.
set -u
out=${OUT:-benchmarks/results}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
stage() {  # stage SECONDS COMMAND...: run one measurement, never longer than SECONDS
  local limit=$1; shift
  echo "=== $* (limit ${limit}s)"
  timeout "$limit" "$@" 2>&1 | grep -v -i "warp"
}
learn_together() {  # learn_together SECONDS: the three blind_nav runs side by side on one card
  local limit=$1 method
  export XLA_PYTHON_CLIENT_PREALLOCATE=false  # three processes share the card's memory
  for method in scaffolder dreamerv3 dreamerv3_privileged; do
    timeout "$limit" python3 -m experiments.run --env=blind_nav --method=$method --seeds=4 \
      --steps=${LEARN_STEPS:-20000} --eval_every=${LEARN_EVAL:-5000} --logdir=/tmp/learn/$method \
      ${LEARN_ARGS:-} > /tmp/learn-$method.log 2>&1 &
  done
  wait
  unset XLA_PYTHON_CLIENT_PREALLOCATE
  for method in scaffolder dreamerv3 dreamerv3_privileged; do
    echo "=== learn $method"; grep -v -i warp /tmp/learn-$method.log | tail -n 8
    mkdir -p /tmp/learn/$method; grep -v -i warp /tmp/learn-$method.log > /tmp/learn/$method/run.log
  done
  { python3 -m experiments.summarize /tmp/learn/{scaffolder,dreamerv3,dreamerv3_privileged}
    echo; python3 -m experiments.summarize /tmp/learn/scaffolder --policy=explore
  } 2>&1 | tee "$out/learn-blind_nav-summary.md"
  tar -czf "$out/learn-blind_nav.tar.gz" --exclude='checkpoints' --exclude='videos' \
    --exclude='events.*' -C /tmp learn
}
side_by_side() {  # side_by_side NAME SECONDS COMMAND...: start one measurement in the background
  local name=$1 limit=$2 barrier=${SCAFFOLDER_BENCH_BARRIER:-}; shift 2
  echo "=== [$name] $* (limit ${limit}s)"
  # a measurement that exits (crash, limit) before the barrier frees those waiting there
  ( timeout "$limit" "$@" > "/tmp/logs/$name.log" 2>&1
    [ -n "$barrier" ] && mkdir -p "${barrier%%:*}" && touch "${barrier%%:*}/exited-$name" ) &
}
together() {  # together SECONDS "NAME|COMMAND" ...: side by side behind one compile barrier
  local limit=$1 item; shift
  mkdir -p /tmp/logs
  export SCAFFOLDER_BENCH_LOCK=/tmp/bench.lock XLA_PYTHON_CLIENT_PREALLOCATE=false
  # timed parts wait for every compile, but for at most 55% of the limit: a compile that
  # never ends must not cost the others their measurement (each log says if it was full)
  export SCAFFOLDER_BENCH_BARRIER=/tmp/barrier-$$:$#:$((limit * 55 / 100))
  for item in "$@"; do side_by_side "${item%%|*}" "$limit" ${item#*|}; done
  wait
  unset SCAFFOLDER_BENCH_LOCK SCAFFOLDER_BENCH_BARRIER XLA_PYTHON_CLIENT_PREALLOCATE
  for item in "$@"; do
    echo "=== ${item%%|*}"; grep -v -i -e warp -e cuda_timer "/tmp/logs/${item%%|*}.log" | tail -n 6
  done
  tar -czf "$out/logs.tar.gz" -C /tmp logs
}
tp="python3 -m benchmarks.throughput --out $out"
# Measurements that several stages share, as "NAME|COMMAND" items for `together`
CUBE_LARGE="cube_large|$tp --env=blind_cube --method=scaffolder --size=large --train_ratio=16 --seeds=1 --num_envs=256 --chunks=3"
PICK_SMALL="pick_small|$tp --env=blind_pick --method=scaffolder --size=small --train_ratio=512 --seeds=1 --num_envs=64 --chunk_steps=2048 --chunks=2"
SEEDS_1="seeds_1|$tp --env=blind_cube --method=scaffolder --size=small --train_ratio=16 --seeds=1 --num_envs=16 --chunk_steps=1024 --chunks=2"
SEEDS_8="seeds_8|$tp --env=blind_cube --method=scaffolder --size=small --train_ratio=16 --seeds=8 --num_envs=16 --chunk_steps=1024 --chunks=2"
DREAMER_1="dreamer_1|$tp --env=blind_cube --method=dreamerv3 --size=small --train_ratio=16 --seeds=1 --num_envs=16 --chunk_steps=1024 --chunks=2"
CUBE_LARGE_GRAPHS="cube_large_graphs|env XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL $tp --env=blind_cube --method=scaffolder --size=large --train_ratio=16 --seeds=1 --num_envs=256 --chunks=3"
HOST_LOOP="host_loop|env SCAFFOLDER_BENCH_STICKY=1 python3 -m benchmarks.host_loop --out $out --env=blind_cube --method=scaffolder --size=small --train_ratio=16 --num_envs=4 --seconds=15 --fused"
HAND_92="hand_92|python3 -m benchmarks.hand_env --out $out --envs 1024 --touch 92 --steps 25 --repeats 2"
HAND_NONE="hand_none|python3 -m benchmarks.hand_env --out $out --envs 1024 --touch none --steps 25 --repeats 2"
HAND_20="hand_20|python3 -m benchmarks.hand_env --out $out --envs 1024 --touch 20 --steps 25 --repeats 2"
HAND_4096="hand_4096|python3 -m benchmarks.hand_env --out $out --envs 4096 --touch 92 --steps 25 --repeats 2"
CUBE_LARGE_NOHOIST="cube_large_nohoist|$tp --env=blind_cube --method=scaffolder --size=large --train_ratio=16 --seeds=1 --num_envs=256 --chunks=3 --agent.rssm.hoist_weight_grads=False"
PROFILE_LARGE="profile_large|python3 -m benchmarks.update_profile --out $out --env=blind_cube --method=scaffolder,dreamerv3 --size=large --iters=5"
PROFILE_UNFUSED="profile_unfused|python3 -m benchmarks.update_profile --out $out --env=blind_cube --method=scaffolder --size=large --iters=5 --agent.imag_fused=False"
PROFILE_UNROLL="profile_unroll|python3 -m benchmarks.update_profile --out $out --env=blind_cube --method=scaffolder --size=large --iters=5 --agent.rssm.unroll=4 --agent.imag_unroll=3"
PROFILE_PICK="profile_pick|python3 -m benchmarks.update_profile --out $out --env=blind_pick --method=scaffolder --size=small --iters=5"
RSSM_LARGE="rssm_large|python3 -m benchmarks.rssm_step --out $out --sizes large --hoist_weight_grads false,true"
RSSM_LARGE_GRAPHS="rssm_large_graphs|env XLA_FLAGS=--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL python3 -m benchmarks.rssm_step --out $out --sizes large"
case "${1:-envs}" in
  # The next lent session, three calls. Each starts its measurements side by side: they compile
  # in parallel, wait at a barrier until every one has compiled (clean timings: no compiler
  # competes with a timed part), then take turns on the card.
  train_side)  # issue 7: the throughput targets
    together ${SIDE_LIMIT:-520} \
      "$CUBE_LARGE" \
      "$PICK_SMALL" \
      "$SEEDS_1" \
      "$SEEDS_8" \
      "$DREAMER_1" \
      "cube_large_noautotune|env XLA_FLAGS=--xla_gpu_autotune_level=0 $tp --env=blind_cube --method=scaffolder --size=large --train_ratio=16 --seeds=1 --num_envs=256 --chunks=3" \
      "cube_large_unroll|$tp --env=blind_cube --method=scaffolder --size=large --train_ratio=16 --seeds=1 --num_envs=256 --chunks=3 --agent.rssm.unroll=4 --agent.imag_unroll=3" \
      "$CUBE_LARGE_GRAPHS" \
      "$HOST_LOOP"
    ;;
  compile_flags)  # issue 7 (third in the plan above): on 2026-12-14 eight measurements
    # compiling side by side took over 6 minutes each (a small dreamerv3 chunk: 355 s) and the large scaffolder
    # chunk alone did not compile within about 170 s. What dominates the GPU compile? Three
    # large runs side by side, differing only in XLA's GEMM autotuning: the default, no Triton
    # GEMMs (cuBLAS only: far fewer candidate kernels to compile and time), no autotuning.
    # Each prints every lowering and compile as it ends; the timed parts give updates/s too.
    together ${SIDE_LIMIT:-540} \
      "$CUBE_LARGE" \
      "cube_large_notriton|env XLA_FLAGS=--xla_gpu_enable_triton_gemm=false ${CUBE_LARGE#*|}" \
      "cube_large_noautotune|env XLA_FLAGS=--xla_gpu_autotune_level=0 ${CUBE_LARGE#*|}"
    ;;
  compile_next)  # issue 7, first in the next session's plan: the time to first step after
    # compile_run overlapped lowering with compiling and took in the initialiser (2026-12-14,
    # git after 9de19ce), under the default and with XLA splitting each GPU module into LLVM
    # modules compiled in parallel threads (the host has 16 cores), and with cuBLAS for every
    # GEMM (no Triton GEMM kernels to generate and compile); the noautotune run of 2026-12-14
    # saved 14% of the chunk's compile only. Also dreamerv3 large, for the measured
    # dreamerv3/scaffolder per-update cost (analytic: 2.66x the FLOPs, 1.45x the latency
    # floor). Side by side behind the barrier: the records' conditions must say so.
    together ${SIDE_LIMIT:-560} \
      "$CUBE_LARGE" \
      "cube_large_llvm_parallel|env XLA_FLAGS=--xla_gpu_enable_llvm_module_compilation_parallelism=true ${CUBE_LARGE#*|}" \
      "cube_large_notriton|env XLA_FLAGS=--xla_gpu_enable_triton_gemm=false ${CUBE_LARGE#*|}" \
      "dreamer_large|$tp --env=blind_cube --method=dreamerv3 --size=large --train_ratio=16 --seeds=1 --num_envs=256 --chunks=3"
    ;;
  compile_warm)  # issue 7: the large run's time to first step alone on the card, cold (empty
    # persistent compilation cache), then the same run again with the cache the first filled:
    # what a repeated or resumed run waits (experiments.run keeps a cache by default). Each
    # record carries compile_cache_requests and compile_cache_hits, which tell the two apart.
    export JAX_COMPILATION_CACHE_DIR=/tmp/xla_cache
    rm -rf "$JAX_COMPILATION_CACHE_DIR"
    stage ${COLD_LIMIT:-380} ${CUBE_LARGE#*|}
    stage ${WARM_LIMIT:-180} ${CUBE_LARGE#*|}
    unset JAX_COMPILATION_CACHE_DIR
    ;;
  compile_pair)  # compile_flags cut to two runs for a short call (under 8 minutes of device
    # time left): the large run under the default and without autotuning, side by side
    together ${SIDE_LIMIT:-420} \
      "$CUBE_LARGE" \
      "cube_large_noautotune|env XLA_FLAGS=--xla_gpu_autotune_level=0 ${CUBE_LARGE#*|}"
    ;;
  compile_parts)  # issue 7 (second in the plan above; short, 300 s, since calls of 2026-12-14
    # were taken back after 2.5-7 minutes): what the GPU compile spends its time on. On the
    # 2-core CPU the large blind_cube parts compile alone in env step 29 s, update 33 s, act 1.5 s
    # (benchmarks/results/2026-12-14-cpu.jsonl), while the GPU chunk took over 170 s: the
    # GPU-only passes (GEMM autotuning, Triton) are the suspects. Each process compiles the
    # env step, then the update, under one XLA setting; the three run side by side (compiles
    # only, so no barrier: the 16 host cores hold them, and the two that autotune share the
    # card for it, which the record's conditions must say).
    CP="python3 -m benchmarks.compile_parts --out $out --env=blind_cube --method=scaffolder --size=large --train_ratio=16 --num_envs=256 --parts=${PARTS:-env_step,update}"
    together ${SIDE_LIMIT:-300} \
      "parts|$CP" \
      "parts_notriton|env XLA_FLAGS=--xla_gpu_enable_triton_gemm=false $CP" \
      "parts_noautotune|env XLA_FLAGS=--xla_gpu_autotune_level=0 $CP"
    ;;
  compile_flags_nav)  # compile_flags on a task whose compile ends within a short call:
    # blind_nav at its own size (xsmall), where three side by side compiled in 112-164 s
    NAV="$tp --env=blind_nav --method=scaffolder --train_ratio=32 --seeds=1 --num_envs=16 --chunk_steps=1024 --chunks=1"
    together ${SIDE_LIMIT:-170} \
      "nav|$NAV" \
      "nav_notriton|env XLA_FLAGS=--xla_gpu_enable_triton_gemm=false $NAV" \
      "nav_noautotune|env XLA_FLAGS=--xla_gpu_autotune_level=0 $NAV"
    ;;
  train_small)  # issue 7's small-size targets, five processes (not eight) side by side; the
    # host loop keeps the card from its first timed part to its end (sticky), so its fused
    # chunk compiles while no other process is timing
    together ${SIDE_LIMIT:-540} \
      "$PICK_SMALL" \
      "$SEEDS_1" \
      "$SEEDS_8" \
      "$DREAMER_1" \
      "$HOST_LOOP"
    ;;
  profile)  # issue 7: where the large update's 106 ms go (per scope, forward/backward,
    # matmul or not; benchmarks/update_profile.py), dreamerv3's beside it, and the small
    # blind_pick update's; the large one also with the two actors' rollouts in two scans
    # (imag_fused off: the code before 2026-12-18's third session) and with its scans
    # unrolled (4 observe, 3 imagine steps an iteration); the RSSM floor, now with the fused
    # rollouts' 2 x 1024-row step. Five processes compile side by side, take turns to time
    together ${SIDE_LIMIT:-480} \
      "$PROFILE_LARGE" \
      "$PROFILE_UNFUSED" \
      "$PROFILE_UNROLL" \
      "$PROFILE_PICK" \
      "$RSSM_LARGE"
    ;;
  train_profile)  # one call for both first stages' essentials: train_small with the large
    # update's profile (scaffolder, then dreamerv3) in the host loop's place
    together ${SIDE_LIMIT:-540} \
      "$PICK_SMALL" \
      "$SEEDS_1" \
      "$SEEDS_8" \
      "$DREAMER_1" \
      "$PROFILE_LARGE"
    ;;
  train_profile_quick)  # train_profile without dreamerv3's small run, for a short call
    together ${SIDE_LIMIT:-400} \
      "$PICK_SMALL" \
      "$SEEDS_1" \
      "$SEEDS_8" \
      "$PROFILE_LARGE"
    ;;
  pick_profile)  # the shortest useful call: the small blind_pick target and the large profile
    together ${SIDE_LIMIT:-300} \
      "$PICK_SMALL" \
      "$PROFILE_LARGE"
    ;;
  train_quick)  # train_small without the host loop, for a call cut short by the device time left
    together ${SIDE_LIMIT:-400} \
      "$PICK_SMALL" \
      "$SEEDS_1" \
      "$SEEDS_8" \
      "$DREAMER_1"
    ;;
  train_core)  # issue 7's targets only, when the device time left holds one short call; the
    # large run also with the observe scan's weight gradients inside its loop (plain autodiff),
    # and the RSSM floor both ways (rssm.hoist_weight_grads: on by default from CPU timings;
    # the GPU's numbers decide)
    together ${SIDE_LIMIT:-440} \
      "$CUBE_LARGE" \
      "$CUBE_LARGE_NOHOIST" \
      "$PICK_SMALL" \
      "$SEEDS_1" \
      "$SEEDS_8" \
      "$DREAMER_1" \
      "$RSSM_LARGE" \
      "$HOST_LOOP"
    ;;
  short)  # the numbers that decide issues 5 and 7 when one short call is all that is left:
    # the hand (touch rule, 256 and 4096 envs) and the RSSM floor with while loops as CUDA
    # graphs, then the two headline training runs with only each other compiling
    together ${ENVS_LIMIT:-160} \
      "$HAND_92" \
      "$HAND_NONE" \
      "hand_256|python3 -m benchmarks.hand_env --out $out --envs 256 --touch 92 --steps 25 --repeats 2" \
      "$HAND_4096" \
      "$RSSM_LARGE" \
      "$RSSM_LARGE_GRAPHS"
    mv "$out/logs.tar.gz" "$out/logs-envs.tar.gz"; rm -rf /tmp/logs
    [ "${TRAIN_LIMIT:-230}" = 0 ] || together ${TRAIN_LIMIT:-230} \
      "$CUBE_LARGE" \
      "$PICK_SMALL"
    ;;
  envs_learn)  # issues 5 and 4 in one call, when two calls are all a session can get: the hand
    # (touch rule, 4096 envs) side by side behind the barrier, then the blind_nav runs
    together ${ENVS_LIMIT:-170} \
      "$HAND_92" \
      "$HAND_NONE" \
      "$HAND_20" \
      "$HAND_4096" \
      "$RSSM_LARGE" \
      "$RSSM_LARGE_GRAPHS" \
      "rssm_large_nographs|env XLA_FLAGS=--xla_gpu_enable_command_buffer= python3 -m benchmarks.rssm_step --out $out --sizes large"
    export LEARN_STEPS=${LEARN_STEPS:-8000} LEARN_EVAL=${LEARN_EVAL:-4000}
    echo "=== learn (limit ${LEARN_LIMIT:-385}s)"; learn_together "${LEARN_LIMIT:-385}"
    ;;
  envs_side)  # issues 5, 6 and 7: touch rule, env counts, reset rounds, RSSM unroll, host loop
    # one measurement per process, so the barrier makes every timing clean (the host loop's
    # second architecture compiles while it keeps its turn: SCAFFOLDER_BENCH_STICKY)
    together ${SIDE_LIMIT:-480} \
      "$HAND_92" \
      "$HAND_NONE" \
      "$HAND_20" \
      "$HAND_4096" \
      "hand_spread_rounds|python3 -m benchmarks.hand_env --out $out --envs 1024 --touch 92 --steps 25 --repeats 2 --spread" \
      "hand_spread_whole|python3 -m benchmarks.hand_env --out $out --envs 1024 --touch 92 --steps 25 --repeats 2 --spread --reset whole" \
      "arm_spread_rounds|python3 -m benchmarks.arm_env --out $out --tasks blind_pick --envs 1024 --steps 25 --repeats 2 --variants cameras --spread" \
      "arm_spread_whole|python3 -m benchmarks.arm_env --out $out --tasks blind_pick --envs 1024 --steps 25 --repeats 2 --variants cameras --spread --reset whole" \
      "rssm_small_1|python3 -m benchmarks.rssm_step --out $out --sizes small --unroll 1" \
      "rssm_small_4|python3 -m benchmarks.rssm_step --out $out --sizes small --unroll 4" \
      "rssm_large_1|python3 -m benchmarks.rssm_step --out $out --sizes large --unroll 1" \
      "rssm_large_4|python3 -m benchmarks.rssm_step --out $out --sizes large --unroll 4" \
      "$HOST_LOOP"
    ;;
  learn_side)  # issue 4: the three blind_nav runs share the card (no timing claims beyond theirs);
    # a budget the limit may cut short: every evaluation is written as it happens, so a run
    # stopped by the limit keeps the scores it reached (REINFORCE updates got cheaper)
    # The spec's train ratio 512 at 4 envs is 2 updates per env step: a 10-minute call then
    # holds under 10k env steps per method, too few to learn anything. So this call trades
    # replay ratio for env steps: ratio 32 over 16 envs (LEARN_ARGS), the same for all methods.
    export LEARN_STEPS=${LEARN_STEPS:-80000} LEARN_EVAL=${LEARN_EVAL:-5000}
    export LEARN_ARGS=${LEARN_ARGS---run.train_ratio=32 --run.num_envs=16}
    echo "=== learn (limit ${LEARN_LIMIT:-530}s)"; learn_together "${LEARN_LIMIT:-530}"
    ;;
  final)  # one lent session for everything: measurements compile side by side and take turns
    # on the card for their timed parts (benchmarks.common.device_turn); then the three blind_nav
    # learning runs share the card. Logs of each measurement: $out/logs.tar.gz.
    mkdir -p /tmp/logs
    export SCAFFOLDER_BENCH_LOCK=/tmp/bench.lock XLA_PYTHON_CLIENT_PREALLOCATE=false
    limit=${MEASURE_LIMIT:-320}
    tp="python3 -m benchmarks.throughput --out $out"
    side_by_side cube_large $limit $tp --env=blind_cube --method=scaffolder --size=large \
      --train_ratio=16 --seeds=1 --num_envs=256 --chunks=3
    side_by_side pick_small $limit $tp --env=blind_pick --method=scaffolder --size=small \
      --train_ratio=512 --seeds=1 --num_envs=64 --chunk_steps=2048 --chunks=2
    for method in scaffolder dreamerv3; do
      for seeds in 1 8; do
        side_by_side seeds_${method}_$seeds $limit $tp --env=blind_cube --method=$method \
          --size=small --train_ratio=16 --seeds=$seeds --num_envs=16 --chunk_steps=1024 --chunks=2
      done
    done
    for size in small large; do
      side_by_side update_$size $limit python3 -m benchmarks.agent_update --out "$out" \
        --env=blind_cube --method=scaffolder,dreamerv3 --size=$size --iters=20
    done
    for touch in 92 none 20; do
      side_by_side hand_$touch $limit python3 -m benchmarks.hand_env --out "$out" --envs 1024 \
        --touch $touch --steps 25 --repeats 2
    done
    side_by_side hand_counts $limit python3 -m benchmarks.hand_env --out "$out" \
      --envs 256,4096 --touch 92 --steps 25 --repeats 2
    side_by_side render $limit python3 -m benchmarks.render_bench --out "$out" --envs 1024 \
      --size 64 --repeats 10 --methods primitive,mjx --scenes blind_pick
    side_by_side rssm $limit python3 -m benchmarks.rssm_step --out "$out" --sizes small,large
    side_by_side host_loop $limit python3 -m benchmarks.host_loop --out "$out" --env=blind_cube \
      --method=scaffolder --size=small --train_ratio=16 --num_envs=4 --seconds=15 --fused
    wait
    unset SCAFFOLDER_BENCH_LOCK
    for log in /tmp/logs/*.log; do echo "=== $log"; grep -v -i warp "$log" | tail -n 4; done
    echo "=== learn (limit ${LEARN_LIMIT:-230}s)"; learn_together "${LEARN_LIMIT:-230}"
    tar -czf "$out/logs.tar.gz" -C /tmp logs $(cd /tmp && echo learn-*.log)
    ;;
  headline)  # the two numbers that matter most, when little device time is left
    stage 80 python3 -m benchmarks.hand_env --out "$out" --envs 1024 --touch 92,none \
      --steps 25 --repeats 2
    stage 160 python3 -m benchmarks.throughput --out "$out" --env=blind_cube \
      --method=scaffolder --size=large --train_ratio=16 --seeds=1 --chunks=2
    ;;
  priority)  # the most important numbers first, when only one machine session can be had
    stage 130 python3 -m benchmarks.hand_env --out "$out" --envs 1024 --touch 92,none \
      --steps 25 --repeats 2
    stage 190 python3 -m benchmarks.throughput --out "$out" --env=blind_cube \
      --method=scaffolder --size=large --train_ratio=16 --seeds=1 --chunks=2
    stage 150 python3 -m benchmarks.throughput --out "$out" --env=blind_pick \
      --method=scaffolder --size=small --train_ratio=512 --seeds=1 --chunks=2
    stage 70 python3 -m benchmarks.arm_env --out "$out" --tasks blind_pick --envs 1024 \
      --steps 25 --repeats 2 --variants cameras
    ;;
  envs)
    stage 150 python3 -m benchmarks.hand_env --out "$out" --envs 1024 --touch 92,none,20 \
      --steps 25 --repeats 2
    stage 100 python3 -m benchmarks.hand_env --out "$out" --envs 256,4096 --touch 92 \
      --steps 25 --repeats 2
    stage 120 python3 -m benchmarks.arm_env --out "$out" --envs 1024 --steps 25 --repeats 2 \
      --variants cameras
    stage 60 python3 -m benchmarks.render_bench --out "$out" --envs 1024 --size 64 \
      --repeats 10 --methods primitive,mjx --scenes blind_pick
    ;;
  train)
    stage 200 python3 -m benchmarks.throughput --out "$out" --env=blind_cube \
      --method=scaffolder --size=large --train_ratio=16 --seeds=1 --chunks=2
    stage 150 python3 -m benchmarks.throughput --out "$out" --env=blind_pick \
      --method=scaffolder --size=small --train_ratio=512 --seeds=1 --chunks=2
    ;;
  scaling)
    stage 200 python3 -m benchmarks.throughput --out "$out" --env=blind_cube \
      --method=scaffolder,dreamerv3 --size=small --train_ratio=16 --seeds=1,8 --chunks=2
    stage 150 python3 -m benchmarks.host_loop --out "$out" --env=blind_cube \
      --method=scaffolder --size=small --train_ratio=16 --num_envs=4 --seconds=30 --fused
    ;;
  learn)  # issue 4: blind_nav, 4 seeds of each bound and scaffolder; summaries to $out
    for method in scaffolder dreamerv3 dreamerv3_privileged; do
      stage 170 python3 -m experiments.run --env=blind_nav --method=$method --seeds=4 \
        --steps=${LEARN_STEPS:-20000} --eval_every=5000 --logdir=/tmp/learn/$method
      cp /tmp/learn/$method/scores.jsonl "$out/blind_nav-$method-scores.jsonl"
      tail -n 3 /tmp/learn/$method/metrics.jsonl > "$out/blind_nav-$method-metrics-tail.jsonl"
    done
    ;;
esac
