/* damagemap map page: draws the layers embedded as JSON in #damagemap-data.
 * Data values are only ever inserted with textContent (never innerHTML), so a photo name
 * containing HTML markup shows as text. Layer names and legend labels are
 * fixed strings written by damagemap itself. */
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
      tr.appendChild(el("td", null, r[1]));
    });
    div.appendChild(table);
    return div;
  }

  var map = L.map("map", { zoomControl: true });
  window.damagemapMap = map; // For scripting the page (the browser test opens popups with it).
  var offline = L.layerGroup();
  var osm = L.tileLayer(data.basemap.url, { maxZoom: 19, attribution: data.basemap.attribution });
  offline.addTo(map);
  var bases = { "No basemap (offline)": offline, "OpenStreetMap (online)": osm };
  var overlays = {};
  var bounds = L.latLngBounds([]);
  var allBounds = L.latLngBounds([]);

  data.layers.forEach(function (spec) {
    function styleOf(f) {
      return L.extend({}, spec.style, (f.properties && f.properties.style) || {});
    }
    var layer = L.geoJSON(spec.geojson, {
      style: styleOf,
      pointToLayer: function (f, latlng) { return L.circleMarker(latlng, styleOf(f)); },
      onEachFeature: function (f, lyr) {
        lyr.bindPopup(function () { return popup(f.properties); }, { maxWidth: 640, minWidth: 280 });
        if (f.properties && f.properties.title) lyr.bindTooltip(el("span", null, f.properties.title));
      }
    });
    var n = layer.getLayers().length;
    status.layers[spec.id] = n;
    var swatch = spec.kind === "point" ? "dm-swatch dm-dot" : "dm-swatch";
    var label = '<span class="' + swatch + '" style="border-color:' + spec.style.color + ';background:' +
      (spec.style.fill === false ? "transparent" : (spec.style.fillColor || spec.style.color)) + '"></span>' +
      spec.name + " (" + n + ")";
    overlays[label] = layer;
    if (spec.visible) {
      layer.addTo(map);
      status.visible[spec.id] = n;
    }
    // Fit to what is shown: a hidden filtered footprint can be kilometres long.
    if (n > 0) (spec.visible ? bounds : allBounds).extend(layer.getBounds());
  });
  if (!bounds.isValid() && allBounds.isValid()) bounds = allBounds;

  L.control.layers(bases, overlays, { collapsed: false, position: "topright" }).addTo(map);
  L.control.scale({ imperial: false }).addTo(map);

  var legend = L.control({ position: "bottomright" });
  legend.onAdd = function () {
    var div = el("div", "dm-legend leaflet-bar");
    div.appendChild(el("div", "dm-legend-title", "Damage probability (photo points)"));
    var bar = el("div", "dm-gradient");
    bar.style.background = data.gradient;
    div.appendChild(bar);
    var ticks = el("div", "dm-ticks");
    ticks.appendChild(el("span", null, "0"));
    ticks.appendChild(el("span", null, "0.5"));
    ticks.appendChild(el("span", null, "1"));
    div.appendChild(ticks);
    data.legend.forEach(function (item) {
      var row = el("div", "dm-legend-row");
      var sw = el("span", item.kind === "point" ? "dm-swatch dm-dot" : "dm-swatch");
      sw.style.borderColor = item.style.color;
      sw.style.background = item.style.fill === false ? "transparent" : (item.style.fillColor || item.style.color);
      if (item.style.dashArray) sw.style.borderStyle = "dashed";
      row.appendChild(sw);
      row.appendChild(el("span", null, item.label + " (" + item.count + ")"));
      div.appendChild(row);
    });
    L.DomEvent.disableClickPropagation(div);
    return div;
  };
  legend.addTo(map);

  var info = L.control({ position: "bottomleft" });
  info.onAdd = function () {
    var div = el("div", "dm-summary leaflet-bar");
    div.appendChild(el("div", "dm-legend-title", data.title));
    var table = el("table", "dm-rows");
    data.summary.forEach(function (r) {
      var tr = table.insertRow();
      tr.appendChild(el("th", null, r[0]));
      tr.appendChild(el("td", null, r[1]));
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
