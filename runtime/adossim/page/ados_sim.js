"use strict";
// ADOS-Sim page (fig. 4.9): the form posts the descriptors to /simulate; the answer lists the
// ten tasks, and the selected task's observed behaviours. The server checks every input; its
// error message is shown here next to the form.
(() => {
  const $ = (id) => document.getElementById(id);
  const form = $("form");
  let last = null;
  let selected = 0;

  function descriptors() {
    const speech = form.querySelector("input[name=speech]:checked");
    return { age: $("age").value, severity: $("severity").value, speech: speech ? speech.value : "" };
  }

  function showError(message, field) {
    for (const id of ["age", "severity"]) $(id).removeAttribute("aria-invalid");
    const box = $("error");
    if (!message) { box.hidden = true; box.textContent = ""; return; }
    box.textContent = message;
    box.hidden = false;
    if (field === "age" || field === "severity") $(field).setAttribute("aria-invalid", "true");
  }

  async function simulate() {
    $("start").disabled = true;
    $("again").disabled = true;
    try {
      const response = await fetch("simulate", {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify(descriptors()),
      });
      const answer = await response.json();
      if (!response.ok) {
        showError(answer.error || `the simulator answered ${response.status}`, answer.field);
        $("result").hidden = true;
        $("observed").hidden = true;
        return;
      }
      showError("");
      last = answer;
      selected = 0;
      render();
    } catch (err) {
      showError(`no answer from the simulator (${err})`);
    } finally {
      $("start").disabled = false;
      $("again").disabled = false;
    }
  }

  function render() {
    const sim = last;
    $("total-value").textContent = String(sim.total);
    $("range").textContent = `total drawn uniformly in ${sim.total_range[0]}–${sim.total_range[1]}`;
    const list = $("tasks");
    list.replaceChildren();
    sim.tasks.forEach((task, i) => {
      const item = document.createElement("li");
      const button = document.createElement("button");
      button.type = "button";
      button.textContent = task.task;
      button.dataset.label = task.label;
      button.setAttribute("aria-pressed", String(i === selected));
      button.addEventListener("click", () => { selected = i; render(); });
      item.append(button);
      list.append(item);
    });
    const task = sim.tasks[selected];
    $("observed-task").textContent = task.task;
    const shown = $("show-features").checked;
    const behaviours = $("behaviours");
    behaviours.replaceChildren();
    for (const b of task.behaviours) {
      const item = document.createElement("li");
      item.textContent = b.text;
      if (shown) {
        const tag = document.createElement("span");
        tag.className = "feature";
        tag.textContent = `${b.feature}=${b.value} ⟨${b.channels}⟩`;
        item.append(tag);
      }
      behaviours.append(item);
    }
    const body = $("features").querySelector("tbody");
    body.replaceChildren();
    for (const [label, value] of Object.entries(sim.features)) {
      const row = document.createElement("tr");
      for (const text of [label, String(value)]) {
        const cell = document.createElement("td");
        cell.textContent = text;
        row.append(cell);
      }
      body.append(row);
    }
    $("features").hidden = !shown;
    const model = sim.model, conversion = sim.conversion;
    $("sources").textContent = `Model: ${model.file}${model.fitted_on ? ", fitted on " + model.fitted_on : ""}` +
      `${model.synthetic ? " (" + model.label + ")" : ""}. Conversion table: ${conversion.file}` +
      `${conversion.illustrative ? " (" + conversion.label + ")" : ""}.`;
    $("result").hidden = false;
    $("observed").hidden = false;
  }

  form.addEventListener("submit", (event) => { event.preventDefault(); simulate(); });
  $("again").addEventListener("click", simulate);
  $("show-features").addEventListener("change", () => { if (last) render(); });
})();
