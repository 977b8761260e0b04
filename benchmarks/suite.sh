#!/usr/bin/env bash
# The GPU measurements still open (BENCHMARKS.md, "Plan for the next GPU time"), as one
# together.sh call: they compile side by side, then take turns on the device.
#
#   bash benchmarks/suite.sh LOGDIR [SECONDS]     # SECONDS: together.sh's time limit (default 420)
#   SMALL=1 bash benchmarks/suite.sh LOGDIR 200   # without the update programs (~100 s compiles)
#   FOCUS=1 bash benchmarks/suite.sh LOGDIR 420   # the update's open A/Bs only (7 programs)
#   SHORT=1 bash benchmarks/suite.sh LOGDIR 400   # a short call: the Pallas render A/Bs, the
#                                                 # 4096-env render, physics and step with it,
#                                                 # and the baseline update beside its Pallas
#                                                 # and autodiff posterior scans and two levers
#
# - the Pallas render kernel against the XLA render (render_ab.py --old pallas, frames saved
#   to LOGDIR/pallas_ab.npz) and in the 16-env step;
# - the GPU's physics against dm_control: solver_parity.py --record, at 'highest' and at JAX's
#   default (TF32), into LOGDIR/par_*.npz; compare them elsewhere with --compare;
# - the 16-env step at both precisions (env.py);
# - with RENDER_TRACE=1, a trace of the render at 2048 envs with its HLO (which code its largest
#   fusions hold), summarised into LOGDIR/render_trace.txt;
# - the render A/B against OLD_RENDER (a render.py of another commit; skipped when unset), with
#   the frames saved to LOGDIR/render_ab.npz;
# - ms per update of the variants never timed on a GPU, with the baseline beside them, and two
#   baseline levers: the decoder without its sub-pixel form, the packed optimizer, and cuBLAS
#   for the gemms (no Triton).
# Afterwards, for instance: cd /tmp && tar czf $OUT/suite.tgz LOGDIR
set -u
logdir=${1:?usage: suite.sh LOGDIR [SECONDS]}
seconds=${2:-420}
mkdir -p "$logdir"
M=XLA_PYTHON_CLIENT_MEM_FRACTION
U="python benchmarks/update.py --repeats 20 --queue 20"
E="python benchmarks/env.py --sizes 16 --parts step --repeats 5 --latency-envs 16"
P="python benchmarks/solver_parity.py --settings 10,4"
O="python benchmarks/update_parts.py --configs baseline --pieces observe --repeats 20"   # the posterior scan alone
cmds=("$M=0.05 python benchmarks/render_ab.py --old pallas --envs 4096 --save $logdir/pallas_ab.npz && $M=0.05 python benchmarks/render_ab.py --old pallas --envs 4096 --tile 256 && $M=0.05 python benchmarks/render_ab.py --old pallas --envs 4096 --tile 64 --num-warps 2 && $M=0.05 python benchmarks/render_ab.py --old pallas --envs 4096 --skip-empty-reflection"
      "$M=0.03 $P --record $logdir/par_highest.npz && $M=0.03 $P --matmul-precision none --record $logdir/par_tf32.npz"
      "$M=0.03 $E" "$M=0.03 $E --matmul-precision none" "$M=0.03 $E --render-backend pallas")
if [ -n "${FOCUS:-}" ]; then
  # What is open for the update, for a call with little budget (7 programs): the defaults
  # (per-tensor optimizer, manual scan) beside the packed optimizer, and the posterior scan
  # alone: manual, and pallas at 1 and 3 pipeline stages and with longer K chunks.
  PO="$O --set train.observe_impl=pallas --pallas-options"
  cmds=("$M=0.15 $U --configs baseline" "$M=0.15 $U --configs baseline --set optim.packed=true"
        "$M=0.1 $O" "$M=0.1 $O --set train.observe_impl=pallas"
        "$M=0.1 $PO '{\"num_stages\": 3}'" "$M=0.1 $PO '{\"num_stages\": 2}'"
        "$M=0.1 $PO '{\"num_stages\": 3, \"k_chunk\": 128}'")
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.05 timeout "$seconds" bash benchmarks/together.sh "$logdir" "${cmds[@]}"
  exit $?
fi
if [ -n "${SHORT:-}" ]; then
  R="python benchmarks/render_ab.py --old pallas --envs 4096"
  cmds=("$M=0.05 $R --save $logdir/pallas_ab.npz && $M=0.05 $R --tile 256 && $M=0.05 $R --skip-empty-reflection"
        "$M=0.05 python benchmarks/env.py --sizes 4096 --parts render physics step --repeats 3 --render-backend pallas"
        "$M=0.1 $U --configs baseline" "$M=0.1 $U --configs baseline --set train.observe_impl=pallas"
        "$M=0.1 $U --configs baseline --set train.observe_impl=autodiff"
        "$M=0.1 $U --configs baseline --set model.cnn.decoder_subpixel=false"
        "$M=0.1 $U --configs baseline --set optim.packed=true"
        "$M=0.05 $O" "$M=0.05 $O --set train.observe_impl=autodiff" "$M=0.05 $O --set train.observe_impl=pallas")
  XLA_PYTHON_CLIENT_MEM_FRACTION=0.05 timeout "$seconds" bash benchmarks/together.sh "$logdir" "${cmds[@]}"
  exit $?
fi
if [ -n "${RENDER_TRACE:-}" ]; then
  cmds+=("$M=0.1 python benchmarks/env.py --sizes 2048 --parts render --repeats 3 --trace $logdir/et --hlo $logdir/eh && python benchmarks/trace_summary.py $logdir/et/2048_render --updates 1 --hlo $logdir/eh/2048_render.hlo.txt --module jit_run_render > $logdir/render_trace.txt")
fi
if [ -n "${OLD_RENDER:-}" ]; then
  cmds+=("$M=0.03 python benchmarks/render_ab.py --old $OLD_RENDER --envs 1024 --save $logdir/render_ab.npz")
fi
if [ -z "${SMALL:-}" ]; then
  cmds+=("$M=0.07 $U --configs baseline" "$M=0.07 $U --configs baseline --set train.observe_impl=autodiff"
         "$M=0.07 $U --configs baseline --set train.observe_impl=pallas"
         "$M=0.07 $U --configs baseline --set model.cnn.decoder_subpixel=false"
         "$M=0.07 $U --configs baseline --set optim.packed=true"
         "XLA_FLAGS=--xla_gpu_enable_triton_gemm=false $M=0.07 $U --configs baseline"
         "XLA_FLAGS=--xla_gpu_enable_split_k_autotuning=false $M=0.07 $U --configs baseline"
         "$M=0.07 $U --configs fkan_pred" "$M=0.07 $U --configs kan_ac"
         "$M=0.12 $U --configs kan_vis" "$M=0.1 $U --configs fkan_vis"
         "$M=0.07 $U --configs kan_ac --set model.kan.contraction=per_basis")
fi
XLA_PYTHON_CLIENT_MEM_FRACTION=0.05 timeout "$seconds" bash benchmarks/together.sh "$logdir" "${cmds[@]}"
