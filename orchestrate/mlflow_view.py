"""How the MLflow 3.x UI shows a sweep: a training experiment, and a saved runs view of its ablation.

Read from the UI that ``mlflow`` 3.18 bundles (``mlflow/server/js/build/static/js``):

* **GenAI vs training view.** The experiment page picks its layout from the experiment tag
  ``mlflow.experimentKind``: ``genai_development`` opens the traces page ("Send your first trace"),
  ``custom_model_development`` the runs table; without the tag the UI guesses, and an experiment whose runs have
  no models is guessed to be GenAI. :func:`mark_training` sets the tag.
* **A view in a URL.** ``#/experiments/<id>/runs?viewStateShareKey=<key>`` loads the view stored in the experiment
  tag ``mlflow.sharedViewState.<key>`` (JSON; the UI's own "Share" button writes these): the search facets
  (``searchFilter``, ``orderByKey`` as ``metrics.`<name>```, ``orderByAsc``, ...) and the table state
  (``selectedColumns``: ``params.`<key>```, ``metrics.`<name>```, ``attributes.`Duration```; ``runsHiddenMode``,
  ...). The view is ignored when the URL carries a search facet of its own. Row expansion is not part of a
  shared view, so the view *lists* the children instead: its filter is ``tags.`mlflow.parentRunId` = '<parent>'``
  (the children only, flat), sorted by the sweep's metric, best first, with the grid keys, the seed, the metric
  and the duration as columns.
* **The sidebar.** The UI's switch between its GenAI and "Model training" sidebars is a browser setting (GenAI
  the first time); the URL parameter ``workflowType=machine_learning`` selects the training one.

:func:`publish_view` derives that view from the store alone (the parent's ``sweep.metric`` / ``sweep.mode``
params, the children's ``grid.<key>`` tags), so it works for any sweep that has run, old ones included.
"""

from __future__ import annotations

import json
from typing import Any

EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
TRAINING_KIND = "custom_model_development"
SHARED_VIEW_PREFIX = "mlflow.sharedViewState."
PARENT_TAG = "mlflow.parentRunId"
GRID_TAG_PREFIX = "grid."
#: The UI's global GenAI / "Model training" switch (kept in the browser, GenAI by default) follows this URL param.
WORKFLOW_PARAM = "workflowType"
TRAINING_WORKFLOW = "machine_learning"
#: Shared-view keys are this prefix + the parent run id (one view per sweep run).
VIEW_KEY_PREFIX = "sweep-"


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


def evaluation_metrics(metric_keys: set[str] | list[str]) -> list[str]:
    """The ``<set>/epe`` and ``<set>/sparsification/ause`` keys among ``metric_keys`` (sets other than the
    training's own ``train`` / ``val``), sorted."""
    return sorted(k for k in metric_keys if "/" in k and k.split("/", 1)[0] not in ("train", "val")
                  and k.split("/", 1)[1] in EVALUATION_COLUMNS)


def view_state(parent_run_id: str, grid_keys: list[str], metric: str, mode: str,
               extra_metrics: list[str] | tuple[str, ...] = ()) -> dict[str, Any]:
    """The shared view of one sweep: its children, sorted by ``metric`` (best first), grid keys as columns, then
    the seed, the metric, ``extra_metrics`` (the evaluations' numbers) and the duration."""
    columns = [column("params", k) for k in grid_keys]
    if "train.seed" not in grid_keys:
        columns.append(column("params", "train.seed"))
    columns += [column("metrics", metric), *(column("metrics", m) for m in extra_metrics if m != metric),
                column("attributes", "Duration")]
    return {
        "searchFilter": f"tags.`{PARENT_TAG}` = '{parent_run_id}'",
        "orderByKey": column("metrics", metric),
        "orderByAsc": mode == "min",
        "selectedColumns": columns,
        "runsHiddenMode": "SHOW_ALL",
    }


def publish_view(client: Any, experiment_id: str, parent_run_id: str) -> str:
    """Store the sweep's runs view as an experiment tag (see the module docstring); returns its share key."""
    parent = client.get_run(parent_run_id)
    metric = parent.data.params.get("sweep.metric", "")
    mode = parent.data.params.get("sweep.mode", "min")
    children = client.search_runs([experiment_id], filter_string=f"tags.`{PARENT_TAG}` = '{parent_run_id}'",
                                  max_results=1000)
    grid_keys = sorted({k[len(GRID_TAG_PREFIX):] for c in children for k in c.data.tags
                        if k.startswith(GRID_TAG_PREFIX)})
    key = f"{VIEW_KEY_PREFIX}{parent_run_id}"
    extra = evaluation_metrics({k for c in children for k in c.data.metrics})
    state = view_state(parent_run_id, grid_keys, metric, mode, extra)
    client.set_experiment_tag(experiment_id, SHARED_VIEW_PREFIX + key, json.dumps(state, separators=(",", ":")))
    mark_training(client, experiment_id)
    return key


def runs_view_url(base_url: str, experiment_id: str, key: str) -> str:
    """The browser address of a published view, with the training sidebar:
    ``http://127.0.0.1:5000/#/experiments/1/runs?workflowType=machine_learning&viewStateShareKey=sweep-…``."""
    return (f"{base_url.rstrip('/')}/#/experiments/{experiment_id}/runs?{WORKFLOW_PARAM}={TRAINING_WORKFLOW}"
            f"&viewStateShareKey={key}")
