// Download the samples on screen as a trace CSV: the same columns, in the same order, as
// `pam-control simulate --out` and /api/runs/{id}/samples.csv (docs/design.md section 5).

/**
 * CSV text of rows i0..i1 of the given columns.
 * @param {Object<string, ArrayLike<number>>} cols
 * @param {number} i0
 * @param {number} i1 one past the last row
 * @param {string[]} columns the trace columns in order (the server's hello: ring.columns)
 * @returns {string}
 */
export function traceCsv(cols, i0, i1, columns) {
  const lines = [columns.join(",")];
  const arrays = columns.map((c) => cols[c]);
  for (let i = i0; i < i1; i++) {
    const row = new Array(arrays.length);
    for (let j = 0; j < arrays.length; j++) {
      const a = arrays[j];
      const v = a ? a[i] : NaN;
      // Unknown values (p_true on a real rig) are empty cells, as in the trace CSV.
      row[j] = v === v ? String(j === 0 ? Math.round(v) : v) : "";
    }
    lines.push(row.join(","));
  }
  return lines.join("\n") + "\n";
}

/**
 * Offer text as a file download.
 * @param {string} text
 * @param {string} filename
 */
export function download(text, filename) {
  const blob = new Blob([text], { type: "text/csv" });
  const url = URL.createObjectURL(blob);
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}
