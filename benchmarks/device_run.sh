#!/usr/bin/env bash
# The figures of benchmarks/RESULTS.md that need a GPU, in one device session (each step under
# its own time limit, so a slow one leaves the others their share; every script writes its JSON
# as it goes). Usage: OUT=dir bash benchmarks/device_run.sh [steps...]
# steps: planar sweep grad_diag ch5 ch5_grad tune_ch4 tune_ch4_x5 tune_ch4_long compare_ch4
# compare_tuned landscape_ch4 h100 grad_check (default: planar tune_ch4
# ch5 tune_ch4_x5 compare_ch4, in that order)
set -u
OUT=${OUT:-runs/device}
mkdir -p "$OUT"
# one compilation cache for the whole machine session: tune_ch4_x5 after tune_ch4 (the same
# program, another start) and a resumed run skip the ~400 s compilation of the gradient
export JAX_COMPILATION_CACHE_DIR=${JAX_CACHE:-/tmp/armhand_jax_cache}
# TUNE_WORLD_CLIP: tune.world_clip for the tuning steps, over the config's (0.001, one vote per
# world; null: the plain mean), and a folder of its own (_wc<value>); TUNE_RESAMPLE likewise
# for tune.resample (false: one noise key for the whole run, also for compare_tuned's
# CMA-ES and random search; folder _rs<value>); TUNE_SMOOTHING for tune.smoothing (a
# schedule such as "{start: 0.3, end: 0.0, schedule: linear}"; folder _sm); TUNE_HORIZON for
# tune.gradient_horizon (s; folder _gh<value>); TUNE_LR and TUNE_LR_END for tune.learning_rate
# and tune.learning_rate_end (the geometric decay's last rate; folders _lr<value>,
# _lre<value>); TUNE_GROWTH for tune.backtrack_growth (folder _bg<value>); TUNE_HORIZON_UNTIL
# for tune.gradient_horizon_until (the exact gradient from that iteration; folder _ghu<value>);
# SIM_ITERATIONS for sim.iterations, the contact solver's iterations (folder _it<value>);
# TUNE_OPTIMIZER for tune.optimizer (adam or normalized; folder _opt<value>); TUNE_MOMENTUM
# for tune.momentum (not with adam; folder _mo<value>); TUNE_PRECONDITION for tune.precondition
# (with TUNE_OPTIMIZER=preconditioned, a mapping such as "{floor: 0.1}"; folder _pc);
# CMP_REUSE: a
# tuning.py results file whose CMA-ES and random search compare_tuned takes instead of
# running them (benchmarks/tuning.py --reuse); CMP_METHODS: compare_tuned's --methods
wc=(); [ -n "${TUNE_WORLD_CLIP:-}" ] && wc=(--set "tune.world_clip=$TUNE_WORLD_CLIP")
[ -n "${TUNE_RESAMPLE:-}" ] && wc+=(--set "tune.resample=$TUNE_RESAMPLE")
[ -n "${TUNE_SMOOTHING:-}" ] && wc+=(--set "tune.smoothing=$TUNE_SMOOTHING")
[ -n "${TUNE_HORIZON:-}" ] && wc+=(--set "tune.gradient_horizon=$TUNE_HORIZON")
[ -n "${TUNE_LR_END:-}" ] && wc+=(--set "tune.learning_rate_end=$TUNE_LR_END")
[ -n "${TUNE_GROWTH:-}" ] && wc+=(--set "tune.backtrack_growth=$TUNE_GROWTH")
[ -n "${TUNE_HORIZON_UNTIL:-}" ] && wc+=(--set "tune.gradient_horizon_until=$TUNE_HORIZON_UNTIL")
[ -n "${SIM_ITERATIONS:-}" ] && wc+=(--set "sim.iterations=$SIM_ITERATIONS")
[ -n "${TUNE_OPTIMIZER:-}" ] && wc+=(--set "tune.optimizer=$TUNE_OPTIMIZER")
[ -n "${TUNE_MOMENTUM:-}" ] && wc+=(--set "tune.momentum=$TUNE_MOMENTUM")
[ -n "${TUNE_PRECONDITION:-}" ] && wc+=(--set "tune.precondition=$TUNE_PRECONDITION")
wcdir=${TUNE_WORLD_CLIP:+_wc$TUNE_WORLD_CLIP}${TUNE_RESAMPLE:+_rs$TUNE_RESAMPLE}${TUNE_SMOOTHING:+_sm}
wcdir=$wcdir${TUNE_HORIZON:+_gh$TUNE_HORIZON}${TUNE_LR:+_lr$TUNE_LR}${TUNE_LR_END:+_lre$TUNE_LR_END}${TUNE_GROWTH:+_bg$TUNE_GROWTH}
wcdir=$wcdir${TUNE_HORIZON_UNTIL:+_ghu$TUNE_HORIZON_UNTIL}${SIM_ITERATIONS:+_it$SIM_ITERATIONS}${TUNE_OPTIMIZER:+_opt$TUNE_OPTIMIZER}${TUNE_MOMENTUM:+_mo$TUNE_MOMENTUM}${TUNE_PRECONDITION:+_pc}
reuse=(); [ -n "${CMP_REUSE:-}" ] && reuse=(--reuse "$CMP_REUSE")
steps=("$@")
[ ${#steps[@]} -eq 0 ] && steps=(planar tune_ch4 ch5 tune_ch4_x5 compare_ch4)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null
quiet() { grep -v -i -E "warp|UserWarning|warnings.warn"; }
for s in "${steps[@]}"; do
  echo "=== $s $(date -u +%FT%TZ)"
  case $s in
    planar)
      timeout "${T_PLANAR:-170}" python3 benchmarks/throughput.py --config configs/ch4_regrasp.yaml \
        --batch ${PLANAR_BATCH:-1 4096 65536} --periods 100 --repeats 3 \
        --grad-batch ${GRAD_BATCH:-1024} --iterations 1 2 4 8 --json "$OUT/throughput_planar.json" 2>&1 | quiet | tail -45 ;;
    sweep)  # solver iterations at the largest batch only (MJX throughput and MJX-MuJoCo agreement)
      timeout "${T_SWEEP:-300}" python3 benchmarks/throughput.py --config configs/ch4_regrasp.yaml \
        --batch ${SWEEP_BATCH:-65536} --periods 100 --repeats 3 --iterations 1 2 4 8 \
        --skip mjx physics cpu grad --json "$OUT/throughput_planar_sweep.json" 2>&1 | quiet | tail -12 ;;
    grad_diag)  # the 1 s planar gradient per world, default and highest matmul precision
      for prec in ${GRAD_PRECISIONS:-default highest}; do
        timeout "${T_GRAD:-280}" python3 benchmarks/throughput.py --config configs/ch4_regrasp.yaml \
          --batch 1 --grad-batch ${GRAD_BATCH:-1024} --repeats 1 --grad-per-world \
          --matmul-precision $prec --skip mjx physics cpu iterations \
          --json "$OUT/throughput_planar_grad_$prec.json" 2>&1 | quiet | tail -6
      done ;;
    ch5)
      timeout "${T_CH5:-110}" python3 benchmarks/throughput.py --config configs/ch5_arm_hand.yaml \
        --batch ${CH5_BATCH:-1 1024 8192} --periods 50 --repeats 2 --grad-batch 256 --skip iterations \
        --json "$OUT/throughput_ch5.json" 2>&1 | quiet | tail -30 ;;
    ch5_grad)  # the chapter 5 gradient of a 1 s rollout (time, memory per world, finiteness);
      # 250 s on an H200 (2026-12-21) did not get through its compilation: a call of its own
      timeout "${T_CH5G:-560}" python3 benchmarks/throughput.py --config configs/ch5_arm_hand.yaml \
        --batch 1 --grad-batch ${CH5_GRAD_BATCH:-256} --repeats 1 --grad-per-world \
        --skip mjx physics cpu iterations \
        --json "$OUT/throughput_ch5_grad.json" 2>&1 | quiet | tail -6 ;;
    tune_ch4|tune_ch4_x5)  # H200: compile ~395 s, then ~1.9 s per iteration (1024 x 0.1 s)
      # the run lives outside $OUT (fresh per call) so that a run cut by its limit resumes from
      # its checkpoint in the next call on the same machine; its files are copied to $OUT.
      # Learning rate 0.5 with the loop's backtracking (tune.backtrack, on by default): the
      # config's 0.05 left the loss flat over the first five steps of the 2026-12-17 H200 run;
      # without backtracking 0.2 diverged at its fourth step in the 2026-12-20 CPU comparison;
      # with it, 0.5 reached 42.8 from 4718 in 12 steps on the CPU (2026-12-21, RESULTS.md)
      scale=0.2; [ "$s" = tune_ch4_x5 ] && scale=5.0
      dir="${TUNE_ROOT:-runs/device}/$s$wcdir"
      from=(--start-scale $scale)
      if [ "$s" = tune_ch4_x5 ]; then
        # the 5x start diverges in every world within 20 ms (CPU, 2026-12-21), where a
        # diverged world counts at a constant with no gradient: first tuned on 10 ms, logged
        # every period (its own ~400 s compilation), then the full horizon from its best
        JAX_DEFAULT_MATMUL_PRECISION=${TUNE_PRECISION:-highest} \
        timeout "${T_TUNE:-540}" python3 -m armhand_jax.cli tune configs/ch4_regrasp.yaml \
          --worlds "${TUNE_WORLDS:-1024}" --iterations "${X5_SHORT_ITERS:-10}" --duration 0.01 \
          --set output.log_every=1 --start-scale 5.0 --no-progress --resume \
          --set tune.checkpoint_every=${TUNE_CKPT:-1} --set tune.learning_rate=${TUNE_LR:-0.5} \
          "${wc[@]}" --out "$dir/short" 2>&1 | quiet | tail -4
        [ -f "$dir/short/params.json" ] || {
          mkdir -p "$OUT/$(basename "$dir")" && cp -r "$dir"/. "$OUT/$(basename "$dir")"/; continue; }
        from=(--start "$dir/short/params.json")
      fi
      JAX_DEFAULT_MATMUL_PRECISION=${TUNE_PRECISION:-highest} \
      timeout "${T_TUNE:-540}" python3 -m armhand_jax.cli tune configs/ch4_regrasp.yaml \
        --worlds "${TUNE_WORLDS:-1024}" --iterations "${TUNE_ITERS:-50}" \
        --duration "${TUNE_DURATION:-0.1}" "${from[@]}" --no-progress --resume \
        --set tune.checkpoint_every=${TUNE_CKPT:-1} --set tune.learning_rate=${TUNE_LR:-0.5} \
        "${wc[@]}" --out "$dir" 2>&1 | quiet | tail -8
      if [ "${VALIDATE:-1}" = 1 ] && [ -f "$dir/params.json" ]; then
        JAX_DEFAULT_MATMUL_PRECISION=${TUNE_PRECISION:-highest} \
        timeout 120 python3 -m armhand_jax.cli validate configs/ch4_regrasp.yaml \
          --params "$dir/params.json" --worlds 8 --duration "${TUNE_DURATION:-0.1}" \
          --engine "${VALIDATE_ENGINE:-mujoco}" "${wc[@]}" \
          --out "$dir/validate" 2>&1 | quiet | tail -5
      fi
      mkdir -p "$OUT/$(basename "$dir")" && cp -r "$dir"/. "$OUT/$(basename "$dir")"/ ;;
    tune_ch4_long)  # continue a tuned run on a longer horizon: the one-vote 0.1 s gains of
      # 2026-12-21 hold over 0.5 s but let the object drift 27 mm over the 3 s regrasp
      # (RESULTS.md); LONG_FROM: a params.json (default: tune_ch4 with TUNE_WORLD_CLIP's folder)
      src=${LONG_FROM:-${TUNE_ROOT:-runs/device}/tune_ch4$wcdir/params.json}
      dir="${TUNE_ROOT:-runs/device}/tune_ch4_long$wcdir"
      JAX_DEFAULT_MATMUL_PRECISION=${TUNE_PRECISION:-highest} \
      timeout "${T_TUNE:-540}" python3 -m armhand_jax.cli tune configs/ch4_regrasp.yaml \
        --worlds "${TUNE_WORLDS:-1024}" --iterations "${LONG_ITERS:-20}" \
        --duration "${LONG_DURATION:-0.5}" --start "$src" --no-progress --resume \
        --set tune.checkpoint_every=${TUNE_CKPT:-1} --set tune.learning_rate=${LONG_LR:-0.1} \
        "${wc[@]}" --out "$dir" 2>&1 | quiet | tail -8
      mkdir -p "$OUT/$(basename "$dir")" && cp -r "$dir"/. "$OUT/$(basename "$dir")"/ ;;
    compare_ch4)
      timeout "${T_CMP:-200}" python3 benchmarks/tuning.py configs/ch4_regrasp.yaml \
        --set tune.worlds=256 --set tune.duration=0.1 --set tune.start_scale=0.2 \
        --set tune.learning_rate=${TUNE_LR:-0.5} --iterations 30 --population 16 --no-progress --json "$OUT/tuning_ch4.json" 2>&1 \
        | quiet | tail -15 ;;
    compare_tuned)  # CMA-ES and random search on the problem of tune_ch4 (run before, same
      # machine, or a run folder carried in: GRADIENT_FROM), its run taken as the gradient
      # method: no second ~400 s gradient compilation
      timeout "${T_CMP:-400}" python3 benchmarks/tuning.py configs/ch4_regrasp.yaml \
        --set tune.worlds=${TUNE_WORLDS:-1024} --set tune.duration=${TUNE_DURATION:-0.1} \
        --set tune.start_scale=0.2 --set tune.learning_rate=${TUNE_LR:-0.5} \
        "${wc[@]}" --gradient-from "${GRADIENT_FROM:-${TUNE_ROOT:-runs/device}/tune_ch4$wcdir}" \
        --generations ${CMP_GENS:-20} "${reuse[@]}" --methods ${CMP_METHODS:-gradient cma_es random_search} \
        --population 16 --no-progress --json "$OUT/tuning_ch4.json" 2>&1 | quiet | tail -15 ;;
    landscape_ch4)  # the loss on lines through the one-key comparison's best params
      # (benchmarks/landscape.py), zoomed on CMA-ES's pit (2026-12-24 on 8 CPU worlds only);
      # LS_FROM: a benchmarks/tuning.py results file of the 1024-world problem
      for ab in "start cma_es" "gradient cma_es"; do
        la=${ab% *}; lb=${ab#* }
        timeout "${T_LS:-200}" python3 benchmarks/landscape.py configs/ch4_regrasp.yaml \
          --set tune.worlds=1024 --set tune.duration=0.1 --set tune.start_scale=0.2 \
          --set tune.learning_rate=0.5 --set tune.resample=false \
          --from "${LS_FROM:-benchmarks/results/tuning_ch4_rsfalse_h200_2026-12-24.json}" \
          --a "$la" --b "$lb" --points ${LS_POINTS:-41} --range ${LS_RANGE:-0.9 1.1} \
          --json "$OUT/landscape_ch4_zoom_${la}_$lb.json" \
          --plot "$OUT/landscape_ch4_zoom_${la}_$lb.png" 2>&1 | quiet | tail -4
      done ;;
    h100)  # the planar closed loop at the largest batch, the CPU pool and the iterations sweep
      timeout "${T_H100:-300}" python3 benchmarks/throughput.py --config configs/ch4_regrasp.yaml \
        --batch ${H100_BATCH:-65536} --periods 100 --repeats 2 --iterations 1 2 4 8 --skip grad \
        --json "$OUT/throughput_planar.json" 2>&1 | quiet | tail -30 ;;
    grad_check)  # the tuning gradient against central differences, float64, short horizon
      XLA_FLAGS="${GC_XLA_FLAGS:---xla_gpu_autotune_level=0}" \
      timeout "${T_GC:-560}" python3 benchmarks/grad_check.py configs/ch4_regrasp.yaml \
        --set tune.worlds=${GC_WORLDS:-16} --set tune.duration=${GC_DURATION:-0.05} \
        --json "$OUT/grad_check_ch4.json" 2>&1 | quiet | tail -20 ;;
  esac
done
echo "=== done $(date -u +%FT%TZ)"
