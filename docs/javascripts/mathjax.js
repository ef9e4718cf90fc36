// MathJax settings for the $...$ and $$...$$ formulas that pymdownx.arithmatex marks. The MathJax these settings
// configure ships with the docs (javascripts/mathjax/tex-svg.js), so the formulas render offline.
window.MathJax = {
  tex: {inlineMath: [["\\(", "\\)"]], displayMath: [["\\[", "\\]"]], processEscapes: true, processEnvironments: true},
  svg: {fontCache: "global"},
  options: {ignoreHtmlClass: ".*|", processHtmlClass: "arithmatex"}
};
