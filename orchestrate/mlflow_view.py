"""How the MLflow 3.x UI shows a sweep: a training experiment, and a saved runs view of its ablation.

:func:`mark_training` makes the UI open the experiment's runs table, not its GenAI layout; :func:`publish_view`
stores a *shared view* of the sweep's trials (loaded by :func:`runs_view_url`), derived from the store alone, so
any sweep that has run gets one. Tags and URL parameters as the UI of ``mlflow`` 3.18 reads them; see
docs/sweeps.md, "The ablation in the MLflow UI".
"""

from __future__ import annotations

import json
from typing import Any

from orchestrate.runs import GRID_TAG_PREFIX, TAG_PARENT

EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
TRAINING_KIND = "custom_model_development"
SHARED_VIEW_PREFIX = "mlflow.sharedViewState."


def column(kind: str, name: str) -> str:
    """The UI's canonical column / sort key: ``params.`loss.sigma```, ``metrics.`val/epe```."""
    return f"{kind}.`{name}`"


def mark_training(client: Any, experiment_id: str) -> None:
    """Tag the experiment as a training (model development) experiment unless it already has a kind."""
    experiment = client.get_experiment(experiment_id)
    if not experiment.tags.get(EXPERIMENT_KIND_TAG):
        client.set_experiment_tag(experiment_id, EXPERIMENT_KIND_TAG, TRAINING_KIND)


#: Metrics of ``orchestrate.evaluate`` (``<set>/<key>``) that the runs view shows beside the sweep's metric.
EVALUATION_COLUMNS = ("epe", "sparsification/ause")


def publish_view(client: Any, experiment_id: str, parent_run_id: str) -> str:
    """Store the sweep's runs view (experiment tag ``mlflow.sharedViewState.<key>``): the parent's children, flat
    (a shared view cannot expand a row), best first; the grid keys, seed, metric, evaluations and duration as
    columns (from the parent's ``sweep.*`` params and the children's ``grid.<key>`` tags). Returns its share key."""
    parent = client.get_run(parent_run_id)
    metric = parent.data.params.get("sweep.metric", "")
    children_filter = f"tags.`{TAG_PARENT}` = '{parent_run_id}'"
    children = client.search_runs([experiment_id], filter_string=children_filter, max_results=1000)
    grid_keys = sorted({k[len(GRID_TAG_PREFIX):] for c in children for k in c.data.tags
                        if k.startswith(GRID_TAG_PREFIX)})
    extra = sorted({k for c in children for k in c.data.metrics  # the evaluations' sets, not train / val
                    if k.partition("/")[2] in EVALUATION_COLUMNS and k.partition("/")[0] not in ("train", "val")})
    seed = [] if "train.seed" in grid_keys else ["train.seed"]
    columns = [*(column("params", k) for k in [*grid_keys, *seed]), column("metrics", metric),
               *(column("metrics", m) for m in extra if m != metric), column("attributes", "Duration")]
    state = {
        "searchFilter": children_filter,
        "orderByKey": column("metrics", metric),
        "orderByAsc": parent.data.params.get("sweep.mode", "min") == "min",
        "selectedColumns": columns,
        "runsHiddenMode": "SHOW_ALL",
    }
    key = f"sweep-{parent_run_id}"  # one view per sweep run
    client.set_experiment_tag(experiment_id, SHARED_VIEW_PREFIX + key, json.dumps(state, separators=(",", ":")))
    mark_training(client, experiment_id)
    return key


def runs_view_url(base_url: str, experiment_id: str, key: str) -> str:
    """The browser address of a published view, with the "Model training" sidebar (``workflowType``; the UI keeps
    its GenAI / training switch in the browser, GenAI by default):
    ``http://127.0.0.1:5000/#/experiments/1/runs?workflowType=machine_learning&viewStateShareKey=sweep-…``."""
    return (f"{base_url.rstrip('/')}/#/experiments/{experiment_id}/runs?workflowType=machine_learning"
            f"&viewStateShareKey={key}")
