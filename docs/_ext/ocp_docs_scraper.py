"""A sphinx-gallery image scraper for the toolbox's own figures.

:mod:`ocp_toolbox.harness.plotting` returns :class:`matplotlib.figure.Figure` objects that pyplot
does not manage (no global figure state), so sphinx-gallery's matplotlib scraper, which
saves pyplot's open figures, does not see them. This scraper saves every such figure a code
block left in the tutorial's globals (the first time it sees it); pyplot's figures are left
to the matplotlib scraper. Named in ``docs/conf.py`` as ``"ocp_docs_scraper.figure_scraper"``,
*before* ``"matplotlib"``: that one closes pyplot's figures, after which they would look
unmanaged here.
"""

from __future__ import annotations

from typing import Any

__all__ = ["figure_scraper"]

_SEEN = "_ocp_docs_saved_figures"


def _figures(value: Any) -> list[Any]:
    from matplotlib.figure import Figure

    if isinstance(value, Figure):
        return [value]
    if isinstance(value, dict):
        return [v for v in value.values() if isinstance(v, Figure)]
    return []


def figure_scraper(block: Any, block_vars: dict[str, Any], gallery_conf: dict[str, Any], **kwargs: Any) -> str:
    """Save the figures the block made that pyplot does not manage; the reST that shows them."""
    from sphinx_gallery.scrapers import figure_rst

    saved: list[Any] = block_vars.setdefault(_SEEN, [])  # the figures themselves: ids could be reused
    paths = []
    for value in list(block_vars["example_globals"].values()):
        for fig in _figures(value):
            if any(fig is s for s in saved):
                continue  # already shown (or pyplot's, seen before the matplotlib scraper closed it)
            saved.append(fig)
            if fig.canvas.manager is not None:
                continue  # pyplot's: the matplotlib scraper, which runs after this one, saves it
            path = next(block_vars["image_path_iterator"])
            fig.savefig(path, dpi=96)
            paths.append(path)
    return figure_rst(paths, gallery_conf["src_dir"])
