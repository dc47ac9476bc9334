/* damagemap map page: draws the layers embedded as JSON in #damagemap-data.
 * Data values are only ever inserted with textContent (never innerHTML), so a photo name
 * containing HTML markup shows as text. Layer names and legend labels are
 * fixed strings written by damagemap itself.
 * Any number may be null (damagemap writes NaN and infinity as null): a null style value
 * keeps the layer's, a null popup or summary value reads "n/a", a null view fits the layers. */
(function () {
  "use strict";
  var data = JSON.parse(document.getElementById("damagemap-data").textContent);
  var status = { ready: false, layers: {}, visible: {}, rendered: 0, thumbs: 0 };
  window.damagemapStatus = status;

  function el(tag, cls, text) {
    var node = document.createElement(tag);
    if (cls) node.className = cls;
    if (text !== undefined && text !== null) node.textContent = String(text);
    return node;
  }

  // A table cell's text: null (a number damagemap could not give) reads "n/a".
  function cellText(v) { return v === null || v === undefined ? "n/a" : v; }

  // Copies the non-null values of each source over target (null keeps what is there).
  function extendDefined(target) {
    for (var i = 1; i < arguments.length; i++) {
      var src = arguments[i] || {};
      for (var k in src) {
        if (Object.prototype.hasOwnProperty.call(src, k) && src[k] !== null && src[k] !== undefined) {
          target[k] = src[k];
        }
      }
    }
    return target;
  }

  function isFiniteNumber(v) { return typeof v === "number" && isFinite(v); }

  // [[south, west], [north, east]] with four finite numbers, else null.
  function validView(v) {
    if (!v || v.length !== 2) return null;
    for (var i = 0; i < 2; i++) {
      if (!v[i] || v[i].length !== 2 || !isFiniteNumber(v[i][0]) || !isFiniteNumber(v[i][1])) return null;
    }
    return v;
  }

  function popup(p) {
    var div = el("div", "dm-popup");
    div.appendChild(el("div", "dm-title", p.title));
    var uri = p.thumb ? data.thumbs[p.thumb] : null;
    if (uri) {
      var img = el("img", "dm-thumb");
      img.alt = "photo | CAM | polygons: " + p.title;
      img.src = uri;
      div.appendChild(img);
    }
    var table = el("table", "dm-rows");
    (p.rows || []).forEach(function (r) {
      var tr = table.insertRow();
      tr.appendChild(el("th", null, r[0]));
      tr.appendChild(el("td", null, cellText(r[1])));
    });
    div.appendChild(table);
    return div;
  }

  var map = L.map("map", { zoomControl: true, doubleClickZoom: true });
  window.damagemapMap = map; // For scripting the page (the browser test opens popups with it).
  var offline = L.layerGroup();
  var osm = L.tileLayer(data.basemap.url, { maxZoom: 19, attribution: data.basemap.attribution });
  var bases = { "No basemap": offline, "OpenStreetMap (online)": osm };
  if (data.offline_tiles) {
    // Tiles embedded in the page (localize.basemap): served from memory, never fetched.
    var Embedded = L.TileLayer.extend({
      getTileUrl: function (c) {
        return data.offline_tiles.tiles[c.z + "/" + c.x + "/" + c.y] ||
          "data:image/gif;base64,R0lGODlhAQABAAAAACH5BAEKAAEALAAAAAABAAEAAAICTAEAOw==";
      }
    });
    var embedded = new Embedded("", {
      minZoom: 0, maxZoom: 22,
      minNativeZoom: data.offline_tiles.minZoom, maxNativeZoom: data.offline_tiles.maxZoom,
      attribution: data.offline_tiles.attribution
    });
    bases = { "Offline basemap (embedded)": embedded, "No basemap": offline, "OpenStreetMap (online)": osm };
    embedded.addTo(map);
    status.basemapTiles = Object.keys(data.offline_tiles.tiles).length;
  } else {
    offline.addTo(map);
  }
  var overlays = {};
  var bounds = L.latLngBounds([]);
  var allBounds = L.latLngBounds([]);
  var voteLayers = [];
  status.minVotes = 1;
  // Set by the measure tool: a click on a feature (whose popup stops the event) still counts.
  var measureHook = null;

  data.layers.forEach(function (spec) {
    function styleOf(f) {
      return extendDefined({}, spec.style, (f.properties && f.properties.style) || {});
    }
    var layer = L.geoJSON(spec.geojson, {
      style: styleOf,
      filter: function (f) {
        var v = f.properties && f.properties.votes;
        return !isFiniteNumber(v) || v >= status.minVotes;
      },
      pointToLayer: function (f, latlng) { return L.circleMarker(latlng, styleOf(f)); },
      onEachFeature: function (f, lyr) {
        lyr.bindPopup(function () { return popup(f.properties); }, { maxWidth: 640, minWidth: 280 });
        if (f.properties && f.properties.title) lyr.bindTooltip(el("span", null, f.properties.title));
        lyr.on("click", function (e) { if (measureHook) measureHook(e); });
      }
    });
    var n = layer.getLayers().length;
    status.layers[spec.id] = n;
    if (spec.geojson.features.some(function (f) { return isFiniteNumber((f.properties || {}).votes); })) {
      voteLayers.push({ layer: layer, spec: spec });
    }
    var swatch = spec.kind === "point" ? "dm-swatch dm-dot" : "dm-swatch";
    var label = '<span class="' + swatch + '" style="border-color:' + spec.style.color + ';background:' +
      (spec.style.fill === false ? "transparent" : (spec.style.fillColor || spec.style.color)) + '"></span>' +
      spec.name + " (" + n + ")";
    overlays[label] = layer;
    if (spec.visible) {
      layer.addTo(map);
      status.visible[spec.id] = n;
    }
    // Fallback view: what is shown (a hidden filtered footprint can be kilometres long).
    if (n > 0) (spec.visible ? bounds : allBounds).extend(layer.getBounds());
  });
  if (!bounds.isValid() && allBounds.isValid()) bounds = allBounds;
  // The first view: photos, used footprints and damage (computed by damagemap), not a
  // parish-sized reference.
  if (validView(data.view)) bounds = L.latLngBounds(data.view);

  // votes >= k: redraw the region layers with only the regions at least k photos agree on.
  function setMinVotes(k) {
    status.minVotes = k;
    status.shownRegions = {};
    voteLayers.forEach(function (v) {
      v.layer.clearLayers();
      v.layer.addData(v.spec.geojson);
      status.shownRegions[v.spec.id] = v.layer.getLayers().length;
    });
  }
  window.damagemapSetMinVotes = setMinVotes;

  L.control.layers(bases, overlays, { collapsed: false, position: "topright" }).addTo(map);
  L.control.scale({ imperial: false }).addTo(map);

  var legend = L.control({ position: "bottomright" });
  legend.onAdd = function () {
    var div = el("div", "dm-legend leaflet-bar");
    div.appendChild(el("div", "dm-legend-title", "Damage probability (photo points, footprint outlines)"));
    var bar = el("div", "dm-gradient");
    bar.style.background = data.gradient;
    div.appendChild(bar);
    var ticks = el("div", "dm-ticks");
    ticks.appendChild(el("span", null, "0"));
    ticks.appendChild(el("span", null, "0.5"));
    ticks.appendChild(el("span", null, "1"));
    div.appendChild(ticks);
    div.appendChild(el("div", "dm-legend-title", "Damage regions: votes (damage photos that agree)"));
    var scale = el("div", "dm-votes");
    data.votes.forEach(function (v) {
      var row = el("div", "dm-legend-row dm-vote-class");
      var sw = el("span", "dm-swatch");
      sw.style.background = v.color;
      sw.style.borderColor = v.color;
      row.appendChild(sw);
      row.appendChild(el("span", null, v.label));
      scale.appendChild(row);
    });
    div.appendChild(scale);
    // The votes >= k filter.
    var filter = el("label", "dm-filter");
    filter.appendChild(el("span", null, "Show regions with votes \u2265 "));
    var select = el("select", "dm-min-votes");
    select.id = "dm-min-votes";
    for (var k = 1; k <= Math.max(1, isFiniteNumber(data.max_votes) ? data.max_votes : 1); k++) {
      var opt = el("option", null, String(k));
      opt.value = String(k);
      select.appendChild(opt);
    }
    select.addEventListener("change", function () { setMinVotes(parseInt(select.value, 10)); });
    filter.appendChild(select);
    div.appendChild(filter);
    // Context layers drawn in one style (the estimates and photos are explained above).
    data.legend.forEach(function (item) {
      if (["reference", "boundary", "filtered_footprints"].indexOf(item.id) < 0) return;
      var row = el("div", "dm-legend-row dm-context");
      var sw = el("span", "dm-swatch");
      sw.style.borderColor = item.style.color;
      sw.style.background = item.style.fill === false ? "transparent" : (item.style.fillColor || item.style.color);
      if (item.style.dashArray) sw.style.borderStyle = "dashed";
      row.appendChild(sw);
      row.appendChild(el("span", null, item.label));
      div.appendChild(row);
    });
    L.DomEvent.disableClickPropagation(div);
    return div;
  };
  legend.addTo(map);

  // Coordinate readout (WGS84) under the pointer.
  var coords = L.control({ position: "bottomleft" });
  coords.onAdd = function () {
    var div = el("div", "dm-coords leaflet-bar", "Move the pointer over the map");
    div.id = "dm-coords";
    map.on("mousemove", function (e) {
      div.textContent = "lat " + e.latlng.lat.toFixed(6) + ", lon " + e.latlng.lng.toFixed(6);
    });
    return div;
  };
  coords.addTo(map);

  // Measure tool: click points for a distance, three or more close an area; double-click or
  // the button again ends, "Clear" removes it. Geodesic on the WGS84 sphere (Leaflet's
  // map.distance for lengths, the spherical excess formula of Leaflet.draw for areas).
  function ringArea(latlngs) {
    var r = 6378137, area = 0, n = latlngs.length;
    if (n < 3) return 0;
    for (var i = 0; i < n; i++) {
      var p1 = latlngs[i], p2 = latlngs[(i + 1) % n];
      area += (p2.lng - p1.lng) * Math.PI / 180 *
        (2 + Math.sin(p1.lat * Math.PI / 180) + Math.sin(p2.lat * Math.PI / 180));
    }
    return Math.abs(area * r * r / 2);
  }
  function fmtLength(m) { return m >= 1000 ? (m / 1000).toFixed(3) + " km" : m.toFixed(1) + " m"; }
  function fmtArea(m2) {
    return Math.round(m2).toLocaleString("en-US") + " m\u00b2 \u00b7 " + (m2 / 1e4).toPrecision(3) +
      " ha \u00b7 " + (m2 / 4046.8564224).toPrecision(3) + " acres";
  }
  var measure = { active: false, points: [], line: null, area: null, markers: L.layerGroup().addTo(map) };
  status.measure = { points: 0, distance_m: 0, area_m2: 0 };
  function redrawMeasure() {
    if (measure.line) map.removeLayer(measure.line);
    if (measure.area) map.removeLayer(measure.area);
    measure.line = measure.area = null;
    var pts = measure.points, dist = 0;
    for (var i = 1; i < pts.length; i++) dist += map.distance(pts[i - 1], pts[i]);
    var a = ringArea(pts);
    if (pts.length >= 3) {
      measure.area = L.polygon(pts, { color: "#0b5", weight: 2, dashArray: "5 4", fillOpacity: 0.1, interactive: false }).addTo(map);
    } else if (pts.length >= 2) {
      measure.line = L.polyline(pts, { color: "#0b5", weight: 2, dashArray: "5 4", interactive: false }).addTo(map);
    }
    status.measure = { points: pts.length, distance_m: dist, area_m2: a };
    measureOut.textContent = pts.length === 0 ? (measure.active ? "Click on the map to measure" : "") :
      "Distance " + fmtLength(dist) + (pts.length >= 3 ? "; area " + fmtArea(a) : "");
  }
  var measureOut = el("div", "dm-measure-result");
  measureOut.id = "dm-measure-result";
  var measureCtl = L.control({ position: "topleft" });
  measureCtl.onAdd = function () {
    var div = el("div", "dm-measure leaflet-bar");
    var btn = el("button", "dm-measure-toggle", "Measure");
    btn.id = "dm-measure-toggle";
    btn.type = "button";
    var clear = el("button", "dm-measure-clear", "Clear");
    clear.id = "dm-measure-clear";
    clear.type = "button";
    btn.addEventListener("click", function () {
      measure.active = !measure.active;
      btn.classList.toggle("dm-on", measure.active);
      map.getContainer().style.cursor = measure.active ? "crosshair" : "";
      if (measure.active) { measure.points = []; measure.markers.clearLayers(); }
      if (measure.active) map.doubleClickZoom.disable(); else map.doubleClickZoom.enable();
      redrawMeasure();
    });
    clear.addEventListener("click", function () {
      measure.points = [];
      measure.markers.clearLayers();
      redrawMeasure();
    });
    div.appendChild(btn);
    div.appendChild(clear);
    div.appendChild(measureOut);
    L.DomEvent.disableClickPropagation(div);
    return div;
  };
  measureCtl.addTo(map);
  function addMeasurePoint(e) {
    if (!measure.active) return;
    measure.points.push(e.latlng);
    L.circleMarker(e.latlng, { radius: 3, color: "#0b5", interactive: false }).addTo(measure.markers);
    redrawMeasure();
  }
  map.on("click", addMeasurePoint);
  measureHook = addMeasurePoint;
  map.on("dblclick", function () {
    if (!measure.active) return;
    measure.active = false;
    map.getContainer().style.cursor = "";
    map.doubleClickZoom.enable();
    document.getElementById("dm-measure-toggle").classList.remove("dm-on");
  });
  map.on("popupopen", function (e) { if (measure.active) map.closePopup(e.popup); });

  var info = L.control({ position: "bottomleft" });
  info.onAdd = function () {
    var div = el("div", "dm-summary leaflet-bar");
    div.appendChild(el("div", "dm-legend-title", data.title));
    var table = el("table", "dm-rows");
    data.summary.forEach(function (r) {
      var tr = table.insertRow();
      tr.appendChild(el("th", null, r[0]));
      tr.appendChild(el("td", null, cellText(r[1])));
    });
    div.appendChild(table);
    L.DomEvent.disableClickPropagation(div);
    return div;
  };
  info.addTo(map);

  if (bounds.isValid()) {
    map.fitBounds(bounds.pad(0.05));
  } else {
    map.setView([0, 0], 2);
    status.empty = true;
  }

  status.thumbs = Object.keys(data.thumbs).length;
  status.rendered = document.querySelectorAll(".leaflet-overlay-pane path").length;
  status.ready = true;
  var out = document.getElementById("damagemap-status");
  out.textContent = JSON.stringify(status);
  out.setAttribute("data-ready", "1");
})();
