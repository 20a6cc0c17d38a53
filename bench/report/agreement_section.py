"""The report's agreement section: methods scored against each other, what a recording without truth allows."""

from __future__ import annotations

import pandas as pd

from bench.core.columns import Column
from bench.report import figures
from bench.report import html as kit
from bench.report.content import FIGURE_NAMES, TRUTH_METHOD, method_colour
from bench.store.reader import StoredRun


class AgreementSection:
    """The agreement part of :class:`bench.report.page.Report` (a mixin: it uses the report's ``run_dir`` and
    ``anchor``)."""

    def _agreement(self) -> str:
        """Methods against each other, where no ground truth is needed: per dataset the worst-instant scores
        of :data:`FIGURE_NAMES` ``agreement`` (method × reference) and the velocity u(z) each method's volumes
        show (``recovered_velocity``); "" when the run has neither file."""
        run = StoredRun(self.run_dir)
        scores, score_note = run.run_table(FIGURE_NAMES.agreement, FIGURE_NAMES.agreement_columns)
        speeds, speed_note = run.run_table(FIGURE_NAMES.recovered_velocity, FIGURE_NAMES.recovered_velocity_columns)
        score_note, speed_note = (kit.note(n) if n else "" for n in (score_note, speed_note))
        if not (score_note or speed_note) and scores is None and speeds is None:
            return ""
        title = "Agreement between methods"
        anchor = self.anchor(2, "agreement", title)
        parts = [score_note, speed_note,
                 "<p>Each method's volume against a reference method's volume, as for a recording without ground "
                 "truth: per dataset the score at the instant where the two agree least (that instant in "
                 "brackets), and the streamwise velocity each method's own volumes show along the beamlets it "
                 "found (valid slices only).</p>"]
        frames = [f for f in (scores, speeds) if f is not None]
        for dataset in dict.fromkeys(str(d) for f in frames for d in f["dataset"]):
            parts.append(f"<h3>{kit.escape(dataset)}</h3>")
            if scores is not None and len(rows := scores[scores["dataset"].astype(str) == dataset]):
                parts += [self._agreement_table(rows, column) for column in FIGURE_NAMES.agreement_scores
                          if column.name in rows]
            if speeds is not None and len(rows := speeds[speeds["dataset"].astype(str) == dataset]):
                parts.append(self._recovered_velocity(dataset, rows))
        return kit.section("agreement", anchor, title, "".join(parts), 2)

    @staticmethod
    def _agreement_table(rows: pd.DataFrame, column: Column) -> str:
        """Method × reference: the worst value of ``column`` over the instants, and that instant."""
        methods = list(dict.fromkeys(str(m) for m in rows["method"]))
        named = set(str(r) for r in rows["reference"])
        # the truth first, then the methods in their order, then any other reference
        references = list(dict.fromkeys(r for r in (TRUTH_METHOD, *methods, *sorted(named)) if r in named))
        cells_of = []
        for method in methods:
            cells = [kit.Cell(kit.coloured(method, method_colour(method)), ("text",))]
            for reference in references:
                pair = rows[(rows["method"].astype(str) == method) & (rows["reference"].astype(str) == reference)]
                pair = pair[pd.to_numeric(pair[column.name], errors="coerce").notna()]
                if not len(pair):
                    cells.append(kit.Cell("–"))
                    continue
                values = pd.to_numeric(pair[column.name])
                worst = pair.loc[values.idxmin() if column.better == "higher" else values.idxmax()]
                cells.append(kit.Cell(f"{kit.escape(column.text(float(worst[column.name])))} "
                                  f'<span class="tag">(t{kit.escape(worst["instant"])})</span>'))
            cells_of.append(("", cells))
        better = {"higher": "higher is better", "lower": "lower is better"}.get(column.better, "")
        return (f"<h4>{kit.escape(column.heading)} ({kit.escape(better)}), worst instant</h4>"
                + kit.table(["method \\ reference", *references], cells_of))

    @staticmethod
    def _recovered_velocity(dataset: str, rows: pd.DataFrame) -> str:
        """u(z) per beamlet, one colour per method (a series per pair of instants when there are several)."""
        pairs = list(dict.fromkeys(rows["pair"]))
        series = []
        truth_first = rows.assign(method=rows["method"].astype(str)).sort_values(
            "method", key=lambda m: m != TRUTH_METHOD, kind="stable")
        for (method, pair), table in truth_first.groupby(["method", "pair"], sort=False):
            label = method if len(pairs) == 1 else f"{method} (pair {pair})"
            series.append(figures.Series(label, method_colour(method), table))
        title = f"{dataset}: velocity recovered by each method"
        image = figures.velocity(series, None, None, lambda z: z, "z (µm)")
        return f"<h4>{kit.escape(title)}</h4>" + kit.image(image, title)
