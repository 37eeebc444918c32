# Prefect 3 project file: shakecam's deployments for a lab server (docs/lab.md, "Lab server:
# Prefect deployment"). From the repository root, with PREFECT_API_URL pointing at the server:
#
#   prefect work-pool create shakecam-lab --type process
#   prefect --no-prompt deploy --all
#   prefect worker start --pool shakecam-lab
#   prefect deployment run run-campaign/shakecam --param campaign_dir=data/campaigns/demo
#
# The code is not copied anywhere: the worker runs the flows from this checkout (no git
# clone, no image, no remote storage). Schema: prefect/cli/deploy/_models.py (Prefect 3.9).
prefect-version: 3.9.4
name: shakecam

# Runs where `prefect deploy` runs (this folder): records the checkout's absolute path.
build:
  - prefect.deployments.steps.run_shell_script:
      id: checkout
      script: pwd
      stream_output: false

# Runs in every flow-run process the worker starts: work in the checkout, so the entrypoints,
# params.yaml and relative paths (data/campaigns, data/results/lab) resolve against it.
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ checkout.stdout }}"

deployments:
  # one campaign, `shakecam run`: `--param campaign_dir=...` is required
  - name: shakecam
    entrypoint: flows/campaign.py:run_campaign
    description: "One campaign (shakecam run): detect, sync, restore, measure, smooth, sysid, metrics, report"
    tags: [shakecam]
    parameters:
      results_dir: null          # null: data/results/lab/<campaign folder name>
      params_file: params.yaml   # relative to the checkout; null: the built-in defaults
      evaluate: false            # true: also the errors against truth/ (synthetic campaigns)
      dask_address: null         # tcp://host:8786: the tasks on a Dask cluster
    schedules: []                # none; docs/lab.md shows how to add one
    work_pool:
      name: shakecam-lab
      work_queue_name: default
      job_variables: {}

  # every campaign of the lab, `shakecam run-all` (resume: finished steps are skipped)
  - name: shakecam
    entrypoint: flows/lab.py:run_lab
    description: "Every campaign of a registry (shakecam run-all), with resume"
    tags: [shakecam]
    parameters:
      campaigns: null            # null: every campaign of the registry
      registry: data/campaigns   # a folder of campaigns, a YAML list, or params.yaml's lab.campaigns
      results_root: data/results/lab
      params_file: params.yaml
      max_concurrent_cameras: 2
      evaluate: false
      resume: true
      dask_address: null
    schedules: []
    # two lab runs on one results root are not guarded against (docs/lab.md): the server
    # queues a second run until the first is done
    concurrency_limit: 1
    work_pool:
      name: shakecam-lab
      work_queue_name: default
      job_variables: {}
