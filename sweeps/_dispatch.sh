# Sourced by the job sweeps: runs the caller's JOBS array through its run_job and aggregate functions, so one file
# works sequentially, as `job K` (GNU parallel), or as a SLURM array task (SLURM_ARRAY_TASK_ID picks the job).
dispatch() {
  case "${1:-}" in
    list) for i in "${!JOBS[@]}"; do echo "$i ${JOBS[$i]}"; done ;;
    ids) seq 0 $((${#JOBS[@]} - 1)) ;;
    job) run_job "$2" ;;
    aggregate) aggregate ;;
    "")
      if [[ -n "${SLURM_ARRAY_TASK_ID:-}" ]]; then
        run_job "$SLURM_ARRAY_TASK_ID"
      else
        for i in "${!JOBS[@]}"; do run_job "$i"; done
        aggregate
      fi ;;
    *) echo "usage: $0 [list | ids | job K | aggregate]" >&2; exit 2 ;;
  esac
}
